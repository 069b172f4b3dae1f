"""The schema of rig files: every table and every key, checked in one place.

:func:`check_config` checks a parsed rig file before anything is built or connected and
returns it with every value converted to SI (a quantity may be written as a number in SI
units or as a string with its unit: ``max_force = 20.0`` or ``max_force = "20 N"``);
:func:`settings_of` makes the typed :class:`drivers.rig.RigSettings` of a checked file. The
rig-level tables (``[clock]``, ``[sim]``, ``[experiment]``, ``[limits]``) are described here;
each device back-end declares its own settings (``SETTINGS``) beside its builder, gathered
through the registry (:func:`device_settings`). Every problem is reported — unknown key (with
the closest valid key), wrong type, wrong unit, value out of range, a limit above what the
hardware tolerates or can measure — each naming the file, the line and the key, in one
:class:`drivers.rig.RigConfigError`.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from core import settings as kinds
from core.settings import Setting
from core.tomllines import key_lines, line_for
from core.validate import ValidationError, closest, finite
from drivers.limits import SafetyLimits
from drivers.load_cell import LoadCellSettings
from drivers.rig import (
    ROLES,
    ClockSettings,
    DeviceSpec,
    ExperimentSettings,
    RigConfigError,
    RigSettings,
    SimSettings,
)

from . import registry

__all__ = ["TABLES", "device_settings", "MOVED", "check_config", "limits_of", "settings_of",
           "force_input_range"]


#: the keys that make a ``[sim] params`` table a power-law-memory truth's (:mod:`models.plm`)
_PLM_KEYS = frozenset({"G", "beta", "g", "theta", "theta_min", "theta_max", "per_decade"})


def _model_params(value: Any) -> Any:
    """A Table II preset name, a table of every SDVES parameter (SI numbers), or a table of
    the power-law-memory truth's parameters (``truth = "plm"``, see :mod:`models.plm`);
    checked by the model itself (imported only when a rig file has one)."""
    from dataclasses import fields

    from models.params import PRESETS, SDVESParams, params_from_spec

    names = [f.name for f in fields(SDVESParams)]
    if isinstance(value, str):
        if value not in PRESETS:
            hint = closest(value, PRESETS)
            raise ValidationError("", f"unknown Table II preset {value!r}"
                                      + (f"; did you mean `{hint}`?" if hint else
                                         f"; known: {', '.join(PRESETS)}"))
        return value
    if isinstance(value, dict) and set(value) & _PLM_KEYS:
        from models.plm import plm_params_from_spec

        try:
            plm_params_from_spec(value)
        except ValueError as exc:
            raise ValidationError("", str(exc)) from None
        return value
    if not isinstance(value, dict):
        raise ValidationError("", f"must be a preset name (e.g. \"1a\") or a table of "
                                  f"{', '.join(names)}, got {value!r}")
    for key in value:
        if key not in names:
            hint = closest(key, names)
            raise ValidationError("", f"unknown SDVES parameter {key!r}"
                                      + (f"; did you mean `{hint}`?" if hint else ""))
    missing = [k for k in names if k not in value]
    if missing:
        raise ValidationError("", f"missing SDVES parameter(s) {', '.join(missing)}")
    out = {k: finite(v, k) for k, v in value.items()}
    try:
        params_from_spec(out)
    except ValueError as exc:
        raise ValidationError("", str(exc)) from None
    return out


# ------------------------------------------------------------------------ the tables
#: the old places of the limits → where they are now
MOVED = {("experiment", "max_force"): "limits", ("experiment", "max_strain"): "limits"}

TABLES: dict[str, dict[str, Setting]] = {
    "clock": {
        "type": Setting(kinds.choice("monotonic", "virtual"),
                        "'monotonic' (wall time, real hardware) or 'virtual' (simulated)"),
        "speed": Setting(kinds.speed, "virtual clock: simulated seconds per wall second (inf = "
                                 "as fast as possible)"),
    },
    "sim": {
        "kind": Setting(kinds.choice("3d", "2d"), "simulated packing: '3d' (stage) or '2d'"),
        "truth": Setting(kinds.choice("sdves", "plm"), "packing truth: 'sdves' (default) or "
                                                  "'plm' (power-law memory, docs/lab-rigs.md)"),
        "params": Setting(_model_params, "truth parameters: Table II preset or a table"),
        "height": Setting(kinds.positive("length"), "3D packing height, m"),
        "contact_position": Setting(kinds.quantity("length"), "3D contact, stage coordinate, m"),
        "effective_area": Setting(kinds.positive("area"), "2D: force = pressure × area, m^2"),
        "length": Setting(kinds.positive("length"), "2D packing length, m"),
    },
    "experiment": {
        "start_position": Setting(kinds.quantity("length"), "stage coordinate of the start, m"),
        "contact_position": Setting(kinds.quantity("length"), "known contact, stage coordinate, m"),
        "approach_velocity": Setting(kinds.positive("velocity"), "start → contact velocity, m/s"),
        "safe_state_timeout": Setting(kinds.positive("time"), "safe-state retry budget, s"),
        "tare_duration": Setting(kinds.positive("time"), "force tare averaging time, s"),
        "effective_area": Setting(kinds.positive("area"), "2D: force = pressure × area, m^2"),
        "length": Setting(kinds.positive("length"), "2D packing length, m"),
        "record_rate": Setting(kinds.positive("frequency"), "recording rate, S/s, of the force "
                                                       "(strain control) or the pressure "
                                                       "(stress control): each row the mean "
                                                       "of rate/record_rate samples"),
        "full_rate_segments": Setting(kinds.step_indices, "with record_rate: steps also kept at "
                                                     "the full rate in fullrate.bin"),
    },
    "limits": {
        "max_force": Setting(kinds.positive("force"), "force trip, N (<= load-cell capacity)"),
        "travel_min": Setting(kinds.quantity("length"), "lowest stage position allowed, m"),
        "travel_max": Setting(kinds.quantity("length"), "highest stage position allowed, m"),
        "min_pressure": Setting(kinds.quantity("pressure"), "lowest pressure setpoint, Pa"),
        "max_pressure": Setting(kinds.quantity("pressure"), "highest pressure setpoint, Pa"),
        "max_strain": Setting(kinds.positive("strain"), "strain trip (1, or '25 %')"),
        "max_following_error": Setting(kinds.positive("length"), "largest distance between "
                                       "the stage and its commanded path, m (default "
                                       "0.1 mm)"),
        "bad_samples": Setting(kinds.whole(0, 100), "isolated NaN/infinite readings "
                               "tolerated per quantity and run (default 0, at most 100)"),
    },
}


def device_settings(role: str, backend: str) -> Mapping[str, Setting]:
    """The settings the back-end ``backend`` of ``role`` declares (its module's
    ``SETTINGS``, read through the registry)."""
    found = registry.backend(role, backend)
    if found is None:
        raise KeyError(f"no back-end {backend!r} for {role}")
    return found.settings()

_TOP = {"name": "rig name", "clock": "[clock]", "sim": "[sim]", "experiment": "[experiment]",
        "limits": "[limits]", "devices": "[devices.ROLE]"}


# ------------------------------------------------------------------------ the check
class _Problems:
    """Collects problems with their file and line."""

    def __init__(self, source: str, text: str | None):
        self.source = source
        self.lines = key_lines(text) if text is not None else {}
        self.items: list[str] = []

    def add(self, path: tuple[str, ...], reason: str, *, table: bool = False) -> None:
        """A problem at key ``path`` (or, ``table=True``, with the table ``path`` itself)."""
        line = line_for(self.lines, ".".join(path))   # the key, else its table
        where = f"{self.source}:{line}" if line else self.source
        parent = ".".join(path[:-1])
        key = f"[{'.'.join(path)}]" if table else (f"[{parent}] {path[-1]}" if parent
                                                    else path[-1])
        self.items.append(f"{where}: {key}: {reason}")

    def unknown(self, path: tuple[str, ...], valid: Mapping[str, Any], what: str) -> None:
        hint = closest(path[-1], valid)
        self.add(path, f"unknown {what}" + (f"; did you mean `{hint}`?" if hint else
                                            f"; valid: {', '.join(valid) or 'none'}"))


def _check_table(problems: _Problems, path: tuple[str, ...], table: Any,
                 schema: Mapping[str, Setting], what: str = "key") -> dict[str, Any]:
    if not isinstance(table, dict):
        problems.add(path, f"must be a table, got {table!r}")
        return {}
    out: dict[str, Any] = {}
    for key, value in table.items():
        setting = schema.get(key)
        if setting is None:
            moved_here = {k: t for (table_name, k), t in MOVED.items()
                          if path and table_name == path[-1]}
            if key in moved_here:
                problems.add(path + (key,), f"moved to [{moved_here[key]}]: write `{key}` in "
                                            f"a [{moved_here[key]}] table")
                continue
            hint = closest(key, [*schema, *moved_here])
            if hint in moved_here:
                problems.add(path + (key,), f"unknown {what}; did you mean `{hint}`? (it "
                                            f"belongs in [{moved_here[hint]}])")
            else:
                problems.unknown(path + (key,), schema, what)
            continue
        try:
            out[key] = setting.read(value)
        except ValidationError as err:
            problems.add(path + (key,), f"{err.reason} ({setting.doc})")
    for key, setting in schema.items():
        if setting.required and key not in table:
            problems.add(path, f"missing required {what} `{key}` ({setting.doc})", table=True)
    return out


def limits_of(config: Mapping[str, Any]) -> SafetyLimits:
    """The SafetyLimits of a checked configuration."""
    return SafetyLimits(**config.get("limits", {}))


def settings_of(config: Mapping[str, Any]) -> RigSettings:
    """The typed settings of a checked configuration (:func:`check_config`'s result)."""
    experiment = dict(config.get("experiment", {}))
    if "full_rate_segments" in experiment:
        experiment["full_rate_segments"] = tuple(experiment["full_rate_segments"])
    clock = config.get("clock", {})
    return RigSettings(
        experiment=ExperimentSettings(**experiment),
        clock=ClockSettings(kind=clock.get("type", "monotonic"),
                            speed=float(clock.get("speed", math.inf))),
        sim=SimSettings(**config["sim"]) if "sim" in config else None,
        limits=limits_of(config),
        devices={role: DeviceSpec(spec["backend"],
                                  {k: v for k, v in spec.items() if k != "backend"})
                 for role, spec in config.get("devices", {}).items()})


def force_input_range(force: Mapping[str, Any]) -> tuple[float, float] | None:
    """(low, high) force in N a load cell with these ``[devices.force]`` settings reads before
    its input clips: the input range (``v_range``, default 10 V; clipping at 99.9 % of it)
    times its nominal N/V from the offset set; None when the N/V is known only after
    connecting (a calibration file)."""
    try:
        cell = LoadCellSettings.from_settings(
            "force", **{k: force[k] for k in ("capacity", "sensitivity", "sensitivity_unit",
                                              "excitation", "amplifier_gain", "calibration",
                                              "calibration_file", "calibration_max_age")
                        if k in force})
    except ValueError:
        return None          # the back-end's own checks report it when the rig is built
    if cell.nominal is None:
        return None
    clip = 0.999 * float(force.get("v_range", 10.0))
    offset = float(force.get("offset", 0.0))
    lo, hi = sorted((cell.nominal * (-clip - offset), cell.nominal * (clip - offset)))
    return lo, hi


def _sim_truth_check(problems: _Problems, sim: Mapping[str, Any]) -> None:
    """``[sim] params`` must be of the ``truth`` chosen: a preset or SDVES table for
    "sdves" (the default), a power-law-memory table for "plm"."""
    if "params" not in sim:
        return
    truth, params = sim.get("truth", "sdves"), sim["params"]
    plm_table = isinstance(params, dict) and bool(set(params) & _PLM_KEYS)
    if truth == "plm" and not plm_table:
        problems.add(("sim", "params"), f"truth = \"plm\" needs a table of power-law-memory "
                                        f"parameters (a, k, b, u_c, G, beta, theta_min, "
                                        f"theta_max[, per_decade]; docs/lab-rigs.md), got "
                                        f"{params!r:.60}")
    elif truth == "sdves" and plm_table:
        problems.add(("sim", "params"), "power-law-memory parameters (G, beta, …) need "
                                        "truth = \"plm\" in [sim] (the default truth is "
                                        "\"sdves\", whose parameters are a Table II preset or "
                                        "a table of SDVES parameters)")


def _cross_checks(problems: _Problems, config: dict[str, Any]) -> None:
    _sim_truth_check(problems, config.get("sim", {}))
    limits = config.get("limits", {})
    lo, hi = limits.get("travel_min"), limits.get("travel_max")
    if lo is not None and hi is not None and not lo < hi:
        problems.add(("limits", "travel_max"), f"travel_max {hi:g} m must be above "
                                               f"travel_min {lo:g} m")
    plo, phi = limits.get("min_pressure"), limits.get("max_pressure")
    if plo is not None and phi is not None and not plo < phi:
        problems.add(("limits", "max_pressure"), f"max_pressure {phi:g} Pa must be above "
                                                 f"min_pressure {plo:g} Pa")
    devices = config.get("devices", {})
    force = devices.get("force", {})
    max_force = limits.get("max_force")
    if max_force is not None and "capacity" in force and max_force > force["capacity"]:
        problems.add(("limits", "max_force"),
                     f"max_force {max_force:g} N exceeds the load cell's capacity "
                     f"{force['capacity']:g} N ([devices.force] capacity)")
    elif max_force is not None and force:
        reach = force_input_range(force)
        if reach is not None and max_force >= reach[1]:
            problems.add(("limits", "max_force"),
                         f"max_force {max_force:g} N is beyond what the load cell can measure, "
                         f"{reach[1]:.4g} N (±{force.get('v_range', 10.0):g} V input range × "
                         f"its N/V, [devices.force]): a force beyond it reads clipped and the "
                         f"limit could never trip; lower max_force or widen the range")
    strain = devices.get("strain", {})
    max_strain = limits.get("max_strain")
    if max_strain is not None and "measurable_range" in strain \
            and max_strain >= strain["measurable_range"][1]:
        problems.add(("limits", "max_strain"),
                     f"max_strain {max_strain:g} is beyond what the strain sensor can measure, "
                     f"{strain['measurable_range'][1]:g} ([devices.strain] measurable_range): "
                     f"the limit could never trip")
    stage = devices.get("stage", {})
    if "min_position" in stage and "max_position" in stage:
        smin, smax = stage["min_position"], stage["max_position"]
        for key in ("travel_min", "travel_max"):
            value = limits.get(key)
            if value is not None and not smin <= value <= smax:
                problems.add(("limits", key), f"{key} {value:g} m lies outside the stage's "
                                              f"travel [{smin:g}, {smax:g}] m")
    pressure = devices.get("pressure", {})
    if "max_pressure" in pressure and phi is not None and phi > pressure["max_pressure"]:
        problems.add(("limits", "max_pressure"),
                     f"max_pressure {phi:g} Pa exceeds the channel's range "
                     f"{pressure['max_pressure']:g} Pa ([devices.pressure] max_pressure)")


def check_config(config: Any, source: str, text: str | None = None) -> dict[str, Any]:
    """Check a parsed rig file against the schema and return it with values in SI.

    Args:
        config: the parsed TOML (a dict).
        source: the file name for messages.
        text: the file's text, for line numbers (None: messages without lines).
    Raises: RigConfigError listing every problem, one per line (``FILE:LINE: KEY: REASON``).
    """
    problems = _Problems(source, text)
    if not isinstance(config, dict):
        raise RigConfigError(f"{source}: a rig file is a TOML table, got {config!r:.60}")
    out: dict[str, Any] = {}
    for key, value in config.items():
        if key not in _TOP:
            problems.unknown((key,), _TOP, "top-level key")
        elif key == "name":
            if isinstance(value, str) and value.strip():
                out["name"] = value
            else:
                problems.add(("name",), f"must be a non-empty string, got {value!r}")
        elif key != "devices":
            out[key] = _check_table(problems, (key,), value, TABLES[key])
    devices = config.get("devices")
    out["devices"] = {}
    if not isinstance(devices, dict) or not devices:
        problems.add(("devices",), "no [devices.ROLE] tables: name at least one device "
                                   f"({', '.join(ROLES)})")
    else:
        for role, spec in devices.items():
            path = ("devices", role)
            if role not in ROLES:
                problems.unknown(path, ROLES, "device role")
                continue
            if not isinstance(spec, dict):
                problems.add(path, f"must be a table, got {spec!r}")
                continue
            name = spec.get("backend")
            known = registry.known_backends(role)
            if name is None:
                problems.add(path, f"missing `backend` (one of {', '.join(known)})", table=True)
                continue
            if not isinstance(name, str) or registry.backend(role, name) is None:
                hint = closest(str(name), known)
                problems.add(path + ("backend",),
                             f"unknown back-end {name!r} for {role}"
                             + (f"; did you mean `{hint}`?" if hint else "")
                             + f" (known: {', '.join(known)})")
                continue
            settings = {k: v for k, v in spec.items() if k != "backend"}
            checked = _check_table(problems, path, settings, device_settings(role, name),
                                   f"setting for back-end {name}")
            out["devices"][role] = {"backend": name, **checked}
    if not problems.items:
        _cross_checks(problems, out)
    if problems.items:
        n = len(problems.items)
        head = problems.items[0] if n == 1 else \
            f"{source}: {n} problems in the rig file:\n  " + "\n  ".join(problems.items)
        raise RigConfigError(head, problems.items)
    return out
