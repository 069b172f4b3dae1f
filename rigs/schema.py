"""The schema of rig files: every table, every key, every back-end's settings — in one place.

:func:`check_config` checks a parsed rig file before anything is built or connected and
returns it with every value converted to SI (a quantity may be written as a number in SI
units or as a string with its unit: ``max_force = 20.0`` or ``max_force = "20 N"``). Every
problem is reported — unknown key (with the closest valid key), wrong type, wrong unit, value
out of range, limit above what the hardware tolerates — each naming the file, the line and the
key, in one :class:`drivers.rig.RigConfigError`.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from core.tomllines import key_lines, line_for
from core.units import DIMENSIONS, parse_quantity
from core.validate import ValidationError, closest, count, finite
from drivers.limits import RigLimits
from drivers.rig import ROLES, RigConfigError

from . import registry

__all__ = ["Setting", "TABLES", "DEVICE_SETTINGS", "MOVED", "check_config", "limits_of"]


# ------------------------------------------------------------------------ value kinds
@dataclass(frozen=True)
class Setting:
    """One key: how its value is read, and what it means.

    Attributes:
        read: value → converted value; raises ValidationError (reason) for a bad one.
        doc: what the key is, with its unit (shown in messages and ``rig check``).
        required: the table must have it.
        to_device: handed to the back-end builder (False: read by the rig layer itself).
    """

    read: Callable[[Any], Any]
    doc: str
    required: bool = False
    to_device: bool = True


def _quantity(dimension: str, *, lo: float = -math.inf, lo_open: bool = False
              ) -> Callable[[Any], float]:
    si = DIMENSIONS[dimension][0]
    unit = "" if si == "1" else f" {si}"

    def read(value: Any) -> float:
        if isinstance(value, str):
            v = parse_quantity(value, dimension)
        else:
            v = finite(value, "", unit=si if unit else "")
        if (v <= lo) if lo_open else (v < lo):
            raise ValidationError("", f"must be {'>' if lo_open else '>='} {lo:g}{unit}, "
                                      f"got {v:g}{unit}")
        return v
    return read


def _positive(dimension: str) -> Callable[[Any], float]:
    return _quantity(dimension, lo=0.0, lo_open=True)


def _non_negative(dimension: str) -> Callable[[Any], float]:
    return _quantity(dimension, lo=0.0)


def _integer(minimum: int = 0, maximum: int | None = None) -> Callable[[Any], int]:
    def read(value: Any) -> int:
        if isinstance(value, float):        # TOML 3.0 is a float: refuse, an int is meant
            raise ValidationError("", f"must be a whole number, got {value!r}")
        n = count(value, "", minimum)
        if maximum is not None and n > maximum:
            raise ValidationError("", f"must be <= {maximum}, got {n}")
        return n
    return read


def _speed(value: Any) -> float:
    """A virtual clock's speed: > 0, ``inf`` allowed (as fast as possible)."""
    if isinstance(value, (int, float)) and not isinstance(value, bool) and value == math.inf:
        return math.inf
    return _positive("number")(value)


def _boolean(value: Any) -> bool:
    if not isinstance(value, bool):
        raise ValidationError("", f"must be true or false, got {value!r}")
    return value


def _text(value: Any) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ValidationError("", f"must be a non-empty string, got {value!r}")
    return value


def _choice(*options: Any) -> Callable[[Any], Any]:
    def read(value: Any) -> Any:
        if isinstance(value, bool) or value not in options:
            hint = closest(str(value), [str(o) for o in options]) if isinstance(value, str) \
                else None
            extra = f" (did you mean `{hint}`?)" if hint else ""
            raise ValidationError("", f"must be one of {', '.join(repr(o) for o in options)}, "
                                      f"got {value!r}{extra}")
        return value
    return read


def _window(dimension: str) -> Callable[[Any], list[float]]:
    one = _quantity(dimension)

    def read(value: Any) -> list[float]:
        if not isinstance(value, list) or len(value) != 2:
            raise ValidationError("", f"must be a pair [low, high], got {value!r}")
        lo, hi = one(value[0]), one(value[1])
        if not lo < hi:
            raise ValidationError("", f"low {lo:g} must be below high {hi:g}")
        return [lo, hi]
    return read


def _step_indices(value: Any) -> list[int]:
    """A list of protocol step indices (0, 1, …)."""
    if not isinstance(value, list):
        raise ValidationError("", f"must be a list of step indices like [0, 2], got {value!r}")
    return [_integer(0)(v) for v in value]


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
    if isinstance(value, dict) and set(value) & {"G", "beta", "g", "theta", "theta_min",
                                                  "theta_max", "per_decade"}:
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
        "type": Setting(_choice("monotonic", "virtual"),
                        "'monotonic' (wall time, real hardware) or 'virtual' (simulated)"),
        "speed": Setting(_speed, "virtual clock: simulated seconds per wall second (inf = "
                                 "as fast as possible)"),
    },
    "sim": {
        "kind": Setting(_choice("3d", "2d"), "simulated packing: '3d' (stage) or '2d'"),
        "truth": Setting(_choice("sdves", "plm"), "packing truth: 'sdves' (default) or "
                                                  "'plm' (power-law memory, docs/lab-rigs.md)"),
        "params": Setting(_model_params, "truth parameters: Table II preset or a table"),
        "height": Setting(_positive("length"), "3D packing height, m"),
        "contact_position": Setting(_quantity("length"), "3D contact, stage coordinate, m"),
        "effective_area": Setting(_positive("area"), "2D: force = pressure × area, m^2"),
        "length": Setting(_positive("length"), "2D packing length, m"),
    },
    "experiment": {
        "start_position": Setting(_quantity("length"), "stage coordinate of the start, m"),
        "contact_position": Setting(_quantity("length"), "known contact, stage coordinate, m"),
        "approach_velocity": Setting(_positive("velocity"), "start → contact velocity, m/s"),
        "safe_state_timeout": Setting(_positive("time"), "safe-state retry budget, s"),
        "tare_duration": Setting(_positive("time"), "force tare averaging time, s"),
        "effective_area": Setting(_positive("area"), "2D: force = pressure × area, m^2"),
        "length": Setting(_positive("length"), "2D packing length, m"),
        "record_rate": Setting(_positive("frequency"), "recording rate, S/s, of the force "
                                                       "(strain control) or the pressure "
                                                       "(stress control): each row the mean "
                                                       "of rate/record_rate samples"),
        "full_rate_segments": Setting(_step_indices, "with record_rate: steps also kept at "
                                                     "the full rate in fullrate.bin"),
    },
    "limits": {
        "max_force": Setting(_positive("force"), "force trip, N (<= load-cell capacity)"),
        "travel_min": Setting(_quantity("length"), "lowest stage position allowed, m"),
        "travel_max": Setting(_quantity("length"), "highest stage position allowed, m"),
        "min_pressure": Setting(_quantity("pressure"), "lowest pressure setpoint, Pa"),
        "max_pressure": Setting(_quantity("pressure"), "highest pressure setpoint, Pa"),
        "max_strain": Setting(_positive("strain"), "strain trip (1, or '25 %')"),
    },
}

_C863_DRIVER: dict[str, Setting] = {
    "baudrate": Setting(_integer(1), "serial baud rate (115200)"),
    "rtscts": Setting(_boolean, "hardware handshake"),
    "timeout": Setting(_positive("time"), "reply timeout, s"),
    "address": Setting(_integer(1, 16), "daisy-chain device number 1..16"),
    "axis": Setting(_text, "axis identifier ('1')"),
    "axis_sign": Setting(_choice(1, -1), "+1: controller counts into the packing, -1: away"),
    "reference_method": Setting(_choice("FRF", "FNL", "FPL"), "homing: FRF, FNL or FPL"),
    "check_errors": Setting(_boolean, "query ERR? after commands"),
    "poll_interval": Setting(_positive("time"), "motion poll interval, s"),
    "exclusive": Setting(_boolean, "open the port exclusively"),
}
_SIM_STAGE: dict[str, Setting] = {
    "min_position": Setting(_quantity("length"), "lower end of travel, m"),
    "max_position": Setting(_quantity("length"), "upper end of travel, m"),
    "max_velocity": Setting(_positive("velocity"), "maximum velocity, m/s"),
    "acceleration": Setting(_positive("acceleration"), "acceleration, m/s^2"),
    "start_position": Setting(_quantity("length"), "position at power-on, m"),
    "reference_position": Setting(_quantity("length"), "position of the reference switch, m"),
    "resolution": Setting(_positive("length"), "position resolution, m"),
}
_FORCE_COMMON: dict[str, Setting] = {
    "calibration": Setting(_quantity("sensitivity", lo=0.0, lo_open=True),
                           "force per volt, N/V"),
    "capacity": Setting(_positive("force"), "load-cell rated capacity, N (the force limit "
                                            "must not exceed it; a mV/V sensitivity needs "
                                            "it)"),
    "sensitivity": Setting(_positive("number"), "load-cell sensitivity, in sensitivity_unit"),
    "sensitivity_unit": Setting(_choice("N/V", "mV/V"), "'N/V' or 'mV/V' (bridge output)"),
    "excitation": Setting(_positive("voltage"), "bridge excitation, V"),
    "amplifier_gain": Setting(_positive("number"), "amplifier gain (V/V)"),
    "calibration_file": Setting(_text, "calibration record written by commissioning"),
    "calibration_max_age": Setting(_positive("time"), "oldest calibration accepted, s"),
    "rate": Setting(_positive("frequency"), "sample rate, S/s"),
    "block_size": Setting(_integer(1), "samples per block handed to the runner"),
    "buffer_size": Setting(_integer(1), "acquisition buffer, samples"),
    "v_range": Setting(_positive("voltage"), "± input range, V"),
    "offset": Setting(_quantity("voltage"), "zero offset, V (tare measures it)"),
}

#: (role, back-end) → its settings (besides ``backend``). Keys the back-end takes that are
#: not listed here are refused, so a typo cannot drop a setting.
DEVICE_SETTINGS: dict[tuple[str, str], dict[str, Setting]] = {
    ("stage", "pi_c863"): {
        "port": Setting(_text, "serial port or pyserial URL ('/dev/ttyUSB0', 'COM3', "
                               "'socket://host:port')", required=True),
        **_C863_DRIVER,
    },
    ("stage", "c863_emulated"): {
        **_SIM_STAGE, **_C863_DRIVER,
        "servo_bandwidth": Setting(_positive("frequency"), "the emulated servo's closed-loop "
                                   "bandwidth, Hz (its following error; default: none)"),
    },
    ("stage", "sim"): {
        **_SIM_STAGE,
        "noise": Setting(_non_negative("length"), "position noise (σ), m"),
        "reference_velocity": Setting(_positive("velocity"), "referencing velocity, m/s"),
        "referenced": Setting(_boolean, "start already referenced"),
    },
    ("force", "ni_usb6211"): {
        **_FORCE_COMMON,
        "channel": Setting(_text, "physical channel ('Dev1/ai0')"),
        "device": Setting(_text, "device name as in NI MAX ('Dev1')"),
        "terminal_config": Setting(_choice("DIFF", "RSE", "NRSE", "PSEUDO_DIFF"),
                                   "DIFF, RSE, NRSE or PSEUDO_DIFF"),
        "amplifier_output": Setting(_positive("voltage"), "± full-scale amplifier output, V"),
        "queue_seconds": Setting(_positive("time"), "reader queue length, s"),
        "read_timeout": Setting(_positive("time"), "DAQ read timeout, s"),
        "rate_tolerance": Setting(_positive("number"), "accepted relative difference between "
                                                       "the requested and the achievable rate"),
    },
    ("force", "sim"): {
        **_FORCE_COMMON,
        "zero_offset": Setting(_quantity("voltage"), "simulated amplifier zero, V"),
        "filter_tau": Setting(_non_negative("time"), "simulated low-pass time constant, s"),
        "noise": Setting(_non_negative("voltage"), "simulated voltage noise (σ), V"),
        "terminal_config": Setting(_choice("DIFF", "RSE", "NRSE", "PSEUDO_DIFF"),
                                   "recorded only (the simulated DAQ channel)"),
        "true_sensitivity": Setting(_quantity("sensitivity", lo=0.0, lo_open=True),
                                    "simulated cell's true sensitivity, N/V"),
        "true_sensitivity_error": Setting(_quantity("number"), "simulated cell's true "
                                          "sensitivity relative to the nominal one, minus 1"),
    },
    ("pressure", "fluigent"): {
        "channel": Setting(_integer(0), "pressure channel index"),
        "channel_id": Setting(_integer(0), "pressure channel unique ID (instead of channel)"),
        "controller_serial": Setting(_integer(0), "serial number of the Link to use"),
        "unit": Setting(_text, "the channel's unit inside the SDK ('mbar', 'kPa', 'psi')"),
        "limits": Setting(_window("pressure"), "software limits [low, high], Pa"),
        "min_interval": Setting(_non_negative("time"), "time between setpoints, s"),
        "vent_tolerance": Setting(_non_negative("pressure"), "vented when below, Pa"),
        "vent_timeout": Setting(_positive("time"), "time for venting, s"),
        "vent_on_close": Setting(_boolean, "vent when the rig closes"),
        "use_device_timestamp": Setting(_boolean, "time-stamp readings with the device clock"),
        "rate": Setting(_positive("frequency"), "pressure readings per second, S/s (at most "
                                                "50: the LineUP refreshes every 20 ms)"),
    },
    ("pressure", "sim"): {
        "max_pressure": Setting(_positive("pressure"), "channel range (0 to this), Pa"),
        "limits": Setting(_window("pressure"), "software limits [low, high], Pa"),
        "response_tau": Setting(_positive("time"), "pressure response time constant, s"),
        "update_period": Setting(_positive("time"), "controller update period, s"),
        "resolution": Setting(_positive("pressure"), "pressure resolution, Pa"),
        "noise": Setting(_non_negative("pressure"), "pressure noise (σ), Pa"),
        "rate": Setting(_positive("frequency"), "pressure readings per second, S/s (at most "
                                                "1 / update_period)"),
    },
    ("strain", "tracking_file"): {
        "path": Setting(_text, "tracking CSV written by the particle tracker", required=True),
        "frame_rate": Setting(_positive("frequency"), "camera frame rate, Hz"),
        "time_base": Setting(_choice("unix", "relative"), "'unix' or 'relative' time column"),
        "origin": Setting(_quantity("number"), "membrane position, file length unit"),
        "direction": Setting(_choice(1, -1), "+1: positions grow away from the membrane"),
        "reference_frame": Setting(_integer(0), "frame whose positions define zero strain"),
        "replay": Setting(_boolean, "replay a finished file at its frame rate"),
        "min_particles": Setting(_integer(1), "fewest particles per frame"),
        "poll": Setting(_positive("time"), "file poll interval, s"),
    },
    ("strain", "sim"): {
        "frame_rate": Setting(_positive("frequency"), "camera frame rate, Hz"),
        "noise": Setting(_non_negative("strain"), "strain noise (σ)"),
    },
}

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


def limits_of(config: Mapping[str, Any]) -> RigLimits:
    """The RigLimits of a checked configuration."""
    return RigLimits(**config.get("limits", {}))


def _cross_checks(problems: _Problems, config: dict[str, Any]) -> None:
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
            checked = _check_table(problems, path, settings, DEVICE_SETTINGS[role, name],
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
