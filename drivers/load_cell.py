"""What the load-cell settings of a rig file mean, and the force calibration file.

Shared by every force-sensor back-end (the NI USB-6211 driver and the simulated load cell), so
that a rig file and its simulated twin mean the same thing.

Settings (``[devices.force]``; SI units)
----------------------------------------
``capacity``
    rated capacity of the load cell, N. The force trip of a run defaults to at most this.
``sensitivity`` with ``sensitivity_unit``
    ``"mV/V"``: the bridge output at ``capacity`` per volt of ``excitation`` (V), as on the load
    cell's certificate; the amplifier multiplies it by ``amplifier_gain`` (V/V, default 1, i.e.
    no amplifier). Force per volt at the DAQ input = capacity / (sensitivity·1e-3 · excitation ·
    amplifier_gain).
    ``"N/V"``: force per volt at the DAQ input (amplifier included; ``amplifier_gain`` is then
    refused as double counting).
``calibration``
    the older spelling of an N/V sensitivity (refused together with ``sensitivity``).
``calibration_file``
    a calibration written by ``softrig calibrate force``: its measured sensitivity replaces the
    nominal one; the run metadata records the file, its date and its age.
``calibration_max_age``
    s; older calibrations give a warning at connect and are flagged in the device report.
``terminal_config``
    the DAQ channel's terminal configuration (handled by the DAQ back-end).

Calibration file (strict JSON, written by :func:`write_calibration`)::

    {"format": "softrig-force-calibration", "version": 1, "date": "2026-12-17T08:00:00+00:00",
     "rig": "...", "device": {"model": "...", "serial": "...", "channel": "..."},
     "points": [{"force_N": 0.0, "mean_V": ..., "std_V": ..., "samples": ..., ...}, ...],
     "result": {"sensitivity_N_per_V": ..., "sensitivity_uncertainty_N_per_V": ..., ...},
     "settings": {...}}
"""
from __future__ import annotations

import datetime as _dt
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from core import settings as kinds
from core.jsonio import write_json
from core.settings import Setting

from .settings import finite, positive

log = logging.getLogger(__name__)

CALIBRATION_FORMAT = "softrig-force-calibration"
CALIBRATION_VERSION = 1
SENSITIVITY_UNITS = ("mV/V", "N/V")


@dataclass(frozen=True)
class CalibrationRecord:
    """A force calibration read from its file.

    Attributes:
        path: the file.
        date: when it was made (timezone-aware UTC).
        serial: serial number of the DAQ device it was made with ("" if unknown).
        sensitivity: N/V at the DAQ input.
        uncertainty: standard uncertainty of ``sensitivity``, N/V.
        data: the whole file's content.
    """

    path: str
    date: _dt.datetime
    serial: str
    sensitivity: float
    uncertainty: float
    data: dict = field(repr=False, default_factory=dict)

    def age(self, now: _dt.datetime | None = None) -> float:
        """Seconds since the calibration was made."""
        now = now or _dt.datetime.now(_dt.timezone.utc)
        return (now - self.date).total_seconds()


def read_calibration(path: str | Path, device: str = "") -> CalibrationRecord:
    """Read a calibration file. ValueError naming the file and the problem when it is missing,
    not strict JSON, of another format, or has a non-finite / zero sensitivity."""
    p = Path(path).expanduser()
    where = f"{device}: calibration_file {str(p)!r}" if device else f"calibration file {p}"
    try:
        text = p.read_text()
    except OSError as exc:
        raise ValueError(f"{where} cannot be read ({exc.strerror or exc}); run `softrig "
                         f"calibrate force --rig RIG` or fix the path") from None
    try:
        data = json.loads(text, parse_constant=_refuse_constant)
    except ValueError as exc:
        raise ValueError(f"{where} is not valid (strict) JSON: {exc}") from None
    if not isinstance(data, dict) or data.get("format") != CALIBRATION_FORMAT:
        raise ValueError(f"{where} is not a softrig force calibration (format "
                         f"{CALIBRATION_FORMAT!r})")
    result = data.get("result") or {}
    try:
        sens = finite(result.get("sensitivity_N_per_V"), "sensitivity_N_per_V", where)
        unc = finite(result.get("sensitivity_uncertainty_N_per_V", math.nan),
                     "sensitivity_uncertainty_N_per_V", where)
        date = _dt.datetime.fromisoformat(str(data.get("date")))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: {exc}") from None
    if sens == 0:
        raise ValueError(f"{where}: sensitivity_N_per_V is zero")
    if date.tzinfo is None:
        date = date.replace(tzinfo=_dt.timezone.utc)
    serial = str((data.get("device") or {}).get("serial", ""))
    return CalibrationRecord(str(p), date, serial, sens, abs(unc), data)


def _refuse_constant(name: str) -> float:
    raise ValueError(f"{name} is not allowed in a calibration file")


def write_calibration(path: str | Path, data: dict) -> Path:
    """Write ``data`` (the calibration file's content, see the module docstring) as strict JSON
    (atomically, :func:`core.jsonio.write_json`). ValueError if it holds NaN or infinity (a
    calibration must not silently lose a number). Returns the path."""
    p = Path(path).expanduser()
    if _has_non_finite(data):
        raise ValueError(f"calibration for {p} holds NaN or infinity: not written")
    p.parent.mkdir(parents=True, exist_ok=True)
    write_json(p, data)
    return p


def _has_non_finite(obj: Any) -> bool:
    if isinstance(obj, float):
        return not math.isfinite(obj)
    if isinstance(obj, dict):
        return any(_has_non_finite(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return any(_has_non_finite(v) for v in obj)
    return False


@dataclass(frozen=True)
class LoadCellSettings:
    """The load-cell part of a force sensor's settings (see the module docstring)."""

    capacity: float | None = None
    nominal: float | None = None          # N/V at the DAQ input from the data sheet
    calibration_file: str | None = None
    calibration_max_age: float | None = None
    description: str = ""                 # how ``nominal`` was obtained

    @classmethod
    def from_settings(cls, name: str, *, capacity: Any = None, sensitivity: Any = None,
                      sensitivity_unit: str | None = None, excitation: Any = None,
                      amplifier_gain: Any = None, calibration: Any = None,
                      calibration_file: str | None = None,
                      calibration_max_age: Any = None) -> "LoadCellSettings":
        """Validate the settings of device ``name``; ValueError naming the setting."""
        cap = None if capacity is None else positive(capacity, "capacity (N)", name)
        if sensitivity is not None and calibration is not None:
            raise ValueError(f"{name}: give sensitivity (with sensitivity_unit) or calibration "
                             f"(N/V), not both")
        nominal: float | None
        if sensitivity is not None:
            unit = sensitivity_unit
            if unit not in SENSITIVITY_UNITS:
                raise ValueError(f"{name}: sensitivity_unit must be one of "
                                 f"{', '.join(SENSITIVITY_UNITS)}, got {unit!r}")
            sens = finite(sensitivity, "sensitivity", name)
            if sens == 0:
                raise ValueError(f"{name}: sensitivity must be non-zero")
            if unit == "N/V":
                if amplifier_gain is not None:
                    raise ValueError(f"{name}: amplifier_gain applies to a mV/V sensitivity; an "
                                     f"N/V sensitivity is per volt at the DAQ input already")
                if excitation is not None:
                    raise ValueError(f"{name}: excitation applies to a mV/V sensitivity only")
                nominal, how = sens, f"{sens:g} N/V"
            else:
                if cap is None:
                    raise ValueError(f"{name}: a mV/V sensitivity needs the capacity (N)")
                if excitation is None:
                    raise ValueError(f"{name}: a mV/V sensitivity needs the excitation (V)")
                exc = positive(excitation, "excitation (V)", name)
                gain = 1.0 if amplifier_gain is None else positive(amplifier_gain,
                                                                   "amplifier_gain", name)
                nominal = cap / (sens * 1e-3 * exc * gain)
                how = (f"{cap:g} N / ({sens:g} mV/V × {exc:g} V × gain {gain:g}) = "
                       f"{nominal:.6g} N/V")
        else:
            for key, value in (("sensitivity_unit", sensitivity_unit),
                               ("excitation", excitation), ("amplifier_gain", amplifier_gain)):
                if value is not None:
                    raise ValueError(f"{name}: {key} given without sensitivity")
            nominal = None if calibration is None else finite(calibration, "calibration", name)
            if nominal == 0:
                raise ValueError(f"{name}: calibration (N/V) must be non-zero")
            how = "" if nominal is None else f"calibration {nominal:g} N/V"
        age = (None if calibration_max_age is None
               else positive(calibration_max_age, "calibration_max_age (s)", name))
        if nominal is None and calibration_file is None:
            raise ValueError(f"{name}: the force sensor needs a sensitivity (sensitivity + "
                             f"sensitivity_unit, or calibration in N/V) or a calibration_file")
        return cls(cap, nominal, None if calibration_file is None else str(calibration_file),
                   age, how)

    def resolve(self, name: str) -> tuple[float, CalibrationRecord | None]:
        """The N/V to use and the calibration record it came from (None: the nominal value).
        Reads ``calibration_file`` (ValueError when it cannot be used) and warns when the
        measured and nominal sensitivities differ by more than 10 %."""
        if self.calibration_file is None:
            assert self.nominal is not None
            return self.nominal, None
        rec = read_calibration(self.calibration_file, name)
        if self.nominal is not None and abs(rec.sensitivity / self.nominal - 1) > 0.10:
            log.warning("%s: calibrated sensitivity %.6g N/V differs from the nominal %s by "
                        "more than 10 %%: check the load cell settings", name, rec.sensitivity,
                        self.description)
        return rec.sensitivity, rec

    def calibration_report(self, rec: CalibrationRecord | None, serial: str = "") -> dict:
        """What the device report says about the calibration in use: source (file or
        nominal), date, age (s), whether it is older than ``calibration_max_age``, serial."""
        if rec is None:
            return {"source": "nominal", "description": self.description,
                    "calibration_file": None, "capacity_N": self.capacity}
        age = rec.age()
        stale = self.calibration_max_age is not None and age > self.calibration_max_age
        return {"source": "calibration_file", "calibration_file": rec.path,
                "date": rec.date.isoformat(), "age_s": age, "max_age_s": self.calibration_max_age,
                "stale": stale, "serial": rec.serial,
                "device_serial": serial,
                "serial_matches": (not serial or not rec.serial or rec.serial == serial),
                "sensitivity_N_per_V": rec.sensitivity,
                "sensitivity_uncertainty_N_per_V": rec.uncertainty,
                "nominal_N_per_V": self.nominal, "capacity_N": self.capacity}

    def warn_if_stale(self, name: str, report: dict) -> None:
        """Log the warnings a calibration report calls for (too old, other device)."""
        if report.get("stale"):
            log.warning("%s: force calibration %s is %.1f days old (calibration_max_age "
                        "%.1f days): recalibrate with `softrig calibrate force`", name,
                        report["calibration_file"], report["age_s"] / 86400,
                        report["max_age_s"] / 86400)
        if not report.get("serial_matches", True):
            log.warning("%s: calibration %s was made with device %s, this is %s", name,
                        report["calibration_file"], report["serial"], report["device_serial"])


class LoadCellCalibration:
    """What a force sensor knows of its load cell, shared by the real and the simulated
    sensor: the settings (:class:`LoadCellSettings`), the calibration record in use and the
    report of where its N/V comes from."""

    name: str

    def _setup_load_cell(self, name: str, **settings: Any) -> float:
        """Resolve the load-cell settings of sensor ``name`` (the keywords of
        :meth:`LoadCellSettings.from_settings`); returns the calibration in N/V. Raises
        ValueError naming the bad setting."""
        self._load_cell = LoadCellSettings.from_settings(name, **settings)
        cal, self._cal_record = self._load_cell.resolve(name)
        self._calibration_source = self._load_cell.calibration_report(self._cal_record)
        return cal

    def _report_calibration(self, serial: str) -> None:
        """At connect: the calibration's source with the device's serial number; a warning
        when the calibration is older than its allowed age."""
        self._calibration_source = self._load_cell.calibration_report(self._cal_record, serial)
        self._load_cell.warn_if_stale(self.name, self._calibration_source)

    @property
    def capacity(self) -> float | None:
        """The load cell's rated capacity in N (None when not configured)."""
        return self._load_cell.capacity

    @property
    def calibration_source(self) -> dict:
        """Where the N/V in use comes from (see ``LoadCellSettings.calibration_report``)."""
        return dict(self._calibration_source)


#: the load-cell settings every force back-end takes (their meaning: the module docstring)
LOAD_CELL_SETTINGS: dict[str, Setting] = {
    "calibration": Setting(kinds.quantity("sensitivity", lo=0.0, lo_open=True),
                           "force per volt, N/V"),
    "capacity": Setting(kinds.positive("force"), "load-cell rated capacity, N (the force limit "
                                            "must not exceed it; a mV/V sensitivity needs "
                                            "it)"),
    "sensitivity": Setting(kinds.positive("number"), "load-cell sensitivity, in sensitivity_unit"),
    "sensitivity_unit": Setting(kinds.choice("N/V", "mV/V"), "'N/V' or 'mV/V' (bridge output)"),
    "excitation": Setting(kinds.positive("voltage"), "bridge excitation, V"),
    "amplifier_gain": Setting(kinds.positive("number"), "amplifier gain (V/V)"),
    "calibration_file": Setting(kinds.text, "calibration record written by commissioning"),
    "calibration_max_age": Setting(kinds.positive("time"), "oldest calibration accepted, s"),
    "rate": Setting(kinds.positive("frequency"), "sample rate, S/s"),
    "block_size": Setting(kinds.whole(1), "samples per block handed to the runner"),
    "buffer_size": Setting(kinds.whole(1), "acquisition buffer, samples"),
    "v_range": Setting(kinds.positive("voltage"), "± input range, V"),
    "offset": Setting(kinds.quantity("voltage"), "zero offset, V (tare measures it)"),
}
