"""Fluigent pressure controller (LineUP Link + Flow EZ) as a ``PressureController``, through
Fluigent's ``Fluigent.SDK``.

The SDK
-------
``Fluigent.SDK`` comes from Fluigent's fgt-SDK release (a zip holding a pip-installable
``fluigent_sdk-<version>.zip`` with the native ``libfgt_SDK.so``; Apache-2.0). It is **not** the
``fluigent-sdk`` on the package index (a placeholder that raises NotImplementedError), and it
imports ``pkg_resources``, so it needs ``setuptools<81``. It is imported only when a device of
this back-end connects.

The SDK never raises: every function returns an ``fgt_ERROR`` (``set``) or returns it first when
called with ``get_error=True`` (``get``). The enum compares equal to ints but is truthy even for
OK, so every code is checked with ``int(err) != 0`` and mapped (with its name) to
:mod:`drivers.errors`:

====  ==============================  =====================
code  SDK name                        exception
====  ==============================  =====================
1     USB_error                       ConnectionLost
2     Wrong_command                   ReplyError
3     No_module_at_index              ConnectionLost
4     Wrong_module                    ReplyError
5     Module_is_sleep                 NotReady
6     Master_error                    DeviceError
7     Failed_init_all_instr           ConnectionLost
8     Wrong_parameter                 LimitExceeded
9/10  Overpressure / Underpressure    LimitExceeded
11    No_instr_found                  ConnectionLost
12    No_modules_found                ConnectionLost
13    No_pressure_controller_found    ConnectionLost
14    Calibrating                     NotReady
15    Dll_dependency_error            DeviceNotAvailable
16    Processing                      NotReady
====  ==============================  =====================

Units and limits
----------------
The interface is in Pa. The SDK's pressure unit is a *session* setting
(``fgt_set_sessionPressureUnit`` changes every channel of the process at once) that a channel can
override (``fgt_set_pressureUnit``). One object owns the session, :data:`SESSION`: it alone calls
``fgt_init`` (once, for every instrument: a second ``fgt_init`` — with or without a list of
serials — re-initialises the instance, dropping the other controllers' channels and resetting
every unit and limit, as Fluigent's library does) and it alone sets the session unit (once, to
the SDK default ``"mbar"``, when the session opens). Each device sets its *own channel's* unit
(setting ``unit``: any SDK unit the driver can convert, see :data:`UNIT_TO_PA`) and at connect
checks the SDK's conversion against its own (the channel's range read in Pa and in the unit must
agree); a unit the SDK refuses or converts differently refuses the connect. Every later
conversion reads the unit in force back from the SDK (``fgt_get_pressureUnit``) and converts with
that, so channels with any mix of units honour their setpoints in Pa even if something else in
the process changes the session unit. One channel can be owned by one device only. An instrument
plugged in after the session opened is seen once every device has closed (the next session).

Other behaviour of Fluigent's library (23.0, seen with its simulated instruments) the driver
allows for: ``fgt_set_pressure`` accepts NaN and infinity with OK (the driver refuses them
first); ``fgt_set_pressureLimit`` compares a pair given in another unit after converting it
back with float32 rounding, so a range end is refused unless kept a hair inside (the driver
keeps a non-zero range end 1 ppm of the span inside); ``fgt_set_pressure`` refuses (8) a value
beyond those limits and, in some units (bar, atm, mmHg, inHg, mmH2O), the very range end it
reports itself (one float32 step inside is accepted), so a setpoint at an end of the advertised
range is sent as the SDK's limit there, 1 ppm of the span inside its range end; a removed
instrument is noticed a moment later (then every call returns 1); ``fgt_calibratePressure``
returns OK and starts refusing orders (14) shortly after; removing an unknown instrument
returns 11.

Software limits (setting ``limits`` = [low, high] in Pa, default the
channel's range) are enforced by the driver *and* sent to the SDK with ``fgt_set_pressureLimit``.
A setpoint outside the limits is refused before anything is sent; ``vent()`` (0 Pa) is always
allowed (the limits given to the SDK are widened to include 0 Pa for that reason).

Timing
------
The LineUP refreshes its data every 20 ms (:data:`REFRESH_PERIOD`): a read sooner than that
returns the same reading again. The run engine therefore reads a channel at most 50 times a
second; setting ``rate`` (readings/s, default 50) may ask for fewer, and a higher one is
refused with ValueError at construction (a block mean of repeated readings would not lower the
noise as the σ/√N of independent ones; see :mod:`rundata.oversample`). Fluigent's
*simulated* LineUP refreshes every 5 ms, but the rate allowed is the real instrument's.
Setpoints are spaced by at least ``min_interval``
(20 ms) on the rig clock: ``set_pressure`` waits out the remainder instead of flooding the SDK.
``pressure()`` returns ``(t, p)`` where ``t`` is the rig time of the measurement, derived from the
device's own 16-bit millisecond timer (``fgt_get_pressure(i, include_timestamp=True)``, wraps
every 65.536 s) by :class:`DeviceTimestampMap`: the timer is unwrapped with the help of the rig
time elapsed between calls, and its offset to the rig clock is the smallest observed
(rig time of the call − device time) over a sliding window — the least-delayed observation, so
``t`` lies just after the real measurement and (apart from the first readings) before the
call returned; successive times never decrease. When the timer is
unusable (not advancing, jumping), the rig time of the call is used instead.

Session
-------
The SDK has one session per process (:data:`SESSION`). Devices share it through a reference
count; the last
``close()`` calls ``fgt_close()``, and an ``atexit`` hook closes every still-open device (venting
it, see ``vent_on_close``) and the session, so ``fgt_close`` always runs. ``Device`` is a context
manager too.
"""
from __future__ import annotations

import atexit
import importlib
import logging
import math
import threading
import weakref
from collections import deque
from collections.abc import Sequence
from types import ModuleType
from typing import Any, SupportsInt

from core import settings as kinds
from core.settings import Setting

from .clock import Clock
from .errors import (
    ConnectionLost,
    DeviceError,
    DeviceNotAvailable,
    DeviceTimeout,
    LimitExceeded,
    NotReady,
    ReplyError,
)
from .interfaces import DeviceInfo, PressureController, check_reading_rate
from .rig import RigConfigError, RigContext
from .settings import finite, integer

log = logging.getLogger(__name__)

#: Pa per SDK pressure unit (keys lower case; the SDK accepts the names in any case). Values
#: as Fluigent's library converts (checked against it at connect): psi = 6894.757 Pa, atm =
#: 101 325 Pa, mmHg = 133.322 Pa, inHg = 3386.39 Pa, mmH2O = 9.80665 Pa, inH2O = 248.84 Pa
#: (the 60 °F inch of water).
UNIT_TO_PA = {"pa": 1.0, "hpa": 100.0, "mbar": 100.0, "kpa": 1000.0, "bar": 100_000.0,
              "psi": 6894.757293168361, "atm": 101_325.0, "mmhg": 133.322387415,
              "inhg": 3386.388640341, "mmh2o": 9.80665, "inh2o": 248.84}
#: s: the LineUP refreshes its data this often (Fluigent's documentation); readings per
#: second are at most its inverse.
REFRESH_PERIOD = 0.020
#: Relative disagreement allowed between the driver's and the SDK's unit conversion (the SDK
#: returns float32 values).
_UNIT_CHECK_RTOL = 1e-4

_INSTALL = ("Fluigent.SDK comes from Fluigent's fgt-SDK release (download the release zip, then "
            "`pip install 'setuptools<81'` and `pip install <release>/Python/fluigent_sdk-"
            "<version>.zip`); the `fluigent-sdk` on the package index is only a placeholder. On "
            "Linux install the release's udev rule for non-root USB access. `--rig sim-2d` runs "
            "without hardware.")

_SDK_ERRORS: dict[int, tuple[str, type[DeviceError], str]] = {
    1: ("USB_error", ConnectionLost, "USB communication failed (unplugged?)"),
    2: ("Wrong_command", ReplyError, "the instrument rejected the command"),
    3: ("No_module_at_index", ConnectionLost, "no module at this channel index"),
    4: ("Wrong_module", ReplyError, "the command does not apply to this module"),
    5: ("Module_is_sleep", NotReady, "the module is asleep"),
    6: ("Master_error", DeviceError, "controller (Link) error"),
    7: ("Failed_init_all_instr", ConnectionLost, "not all instruments could be initialised"),
    8: ("Wrong_parameter", LimitExceeded, "parameter refused (e.g. setpoint out of range)"),
    9: ("Overpressure", LimitExceeded, "overpressure"),
    10: ("Underpressure", LimitExceeded, "underpressure"),
    11: ("No_instr_found", ConnectionLost, "no Fluigent instrument found (plugged in? udev rule "
                                           "for non-root access installed?)"),
    12: ("No_modules_found", ConnectionLost, "no modules found on the controller"),
    13: ("No_pressure_controller_found", ConnectionLost, "no pressure controller found"),
    14: ("Calibrating", NotReady, "the channel is calibrating (3-8 s); orders are ignored"),
    15: ("Dll_dependency_error", DeviceNotAvailable, "the SDK's native library is missing a "
                                                    "dependency"),
    16: ("Processing", NotReady, "the instrument is busy processing"),
}


def map_sdk_error(err: SupportsInt, what: str, device: str) -> DeviceError | None:
    """The exception for an SDK return code, or None when it is OK (code 0).

    Args:
        err: the ``fgt_ERROR`` (or int) the SDK returned.
        what: what the driver was doing, for the message.
        device: device name.
    """
    code = int(err)
    if code == 0:
        return None
    name, cls, meaning = _SDK_ERRORS.get(code, (str(err), DeviceError, "SDK error"))
    return cls(f"{meaning} [while {what}]", device=device, code=code, vendor_text=name)


def import_sdk(device: str = "") -> ModuleType:
    """Import ``Fluigent.SDK``; DeviceNotAvailable with install instructions when missing."""
    try:
        sdk = importlib.import_module("Fluigent.SDK")
    except ModuleNotFoundError as exc:
        if exc.name == "pkg_resources":
            raise DeviceNotAvailable(
                "Fluigent.SDK is installed but imports pkg_resources, which setuptools>=81 no "
                "longer has: `pip install 'setuptools<81'`", device=device) from exc
        raise DeviceNotAvailable(f"Fluigent.SDK is not installed ({exc}). {_INSTALL}",
                                 device=device) from exc
    except NotImplementedError as exc:
        raise DeviceNotAvailable(
            f"the installed Fluigent package is the package index's placeholder ({exc}): "
            f"`pip uninstall fluigent-sdk`, then {_INSTALL}", device=device) from exc
    except OSError as exc:
        raise DeviceNotAvailable(f"Fluigent.SDK could not load its native library ({exc}). "
                                 f"{_INSTALL}", device=device) from exc
    except ImportError as exc:
        raise DeviceNotAvailable(f"importing Fluigent.SDK failed ({exc}). {_INSTALL}",
                                 device=device) from exc
    if not hasattr(sdk, "fgt_set_pressure"):
        raise DeviceNotAvailable(f"the installed Fluigent.SDK has no fgt_set_pressure: not "
                                 f"Fluigent's SDK. {_INSTALL}", device=device)
    return sdk


class _Session:
    """The process-wide SDK session shared by every Fluigent device: the one owner of
    ``fgt_init``, ``fgt_close`` and the session pressure unit, and the register of which device
    owns which channel."""

    #: The session unit set when the session opens (the SDK's default).
    UNIT = "mbar"

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.sdk: Any = None
        self.devices: weakref.WeakSet = weakref.WeakSet()
        self.channels: dict[int, str] = {}        # indexID -> owning device name
        self._atexit = False

    def acquire(self, sdk: Any, device: "FluigentPressureController") -> None:
        """Register ``device``; the first one opens the session (``fgt_init`` for every
        instrument, session unit :attr:`UNIT`). Raises the mapped SDK error (the session is
        released again) when that fails."""
        with self.lock:
            if self.sdk is not None and self.sdk is not sdk:
                if len(self.devices):
                    raise DeviceError("a different Fluigent.SDK module is already in use in "
                                      "this process", device=device.name)
            opening = not len(self.devices) or self.sdk is None
            self.sdk = sdk
            self.devices.add(device)
            if not self._atexit:
                atexit.register(self.shutdown)
                self._atexit = True
            if opening:
                self.channels.clear()
                try:
                    _check(sdk.fgt_init(), "initialising the Fluigent session (fgt_init)",
                           device.name)
                    _check(sdk.fgt_set_sessionPressureUnit(self.UNIT),
                           f"setting the session unit to {self.UNIT}", device.name)
                except BaseException:
                    self.release(device)
                    raise

    def claim(self, index_id: int, device: str) -> None:
        """Give channel ``index_id`` to ``device``; DeviceError if another device owns it."""
        with self.lock:
            owner = self.channels.get(index_id)
            if owner is not None and owner != device:
                raise DeviceError(f"pressure channel ID {index_id} is already used by device "
                                  f"{owner!r} in this process: one channel, one device",
                                  device=device)
            self.channels[index_id] = device

    def release(self, device: "FluigentPressureController") -> None:
        """Forget ``device`` (and its channel); the last one out closes the SDK session."""
        with self.lock:
            self.devices.discard(device)
            for uid, owner in list(self.channels.items()):
                if owner == device.name and device.sdk_channel_id == uid:
                    del self.channels[uid]
            if not len(self.devices) and self.sdk is not None:
                sdk, self.sdk = self.sdk, None
                self.channels.clear()
                try:
                    err = sdk.fgt_close()
                    if int(err) != 0:
                        log.warning("fgt_close returned %s", err)
                except Exception as exc:  # noqa: BLE001 - closing must not fail
                    log.warning("fgt_close failed: %s", exc)

    def shutdown(self) -> None:
        """atexit: close (vent) every open device and end the session."""
        for dev in list(self.devices):
            try:
                dev.close()
            except Exception:  # noqa: BLE001
                pass
        with self.lock:
            self.channels.clear()
            if self.sdk is not None:
                sdk, self.sdk = self.sdk, None
                try:
                    sdk.fgt_close()
                except Exception:  # noqa: BLE001
                    pass


def _check(err: Any, what: str, device: str) -> None:
    """Raise the mapped exception for an SDK return code that is not OK."""
    exc = map_sdk_error(err, what, device)
    if exc is not None:
        raise exc


SESSION = _Session()


class DeviceTimestampMap:
    """Maps a device's wrapping millisecond timer onto the rig clock.

    ``map(ms, t_call)`` takes the device timestamp of a reading (ms, modulo ``period_ms``) and the
    rig time ``t_call`` (s) at which the reading was obtained, and returns the rig time (s) of the
    measurement. The timer is unwrapped using the rig time elapsed since the previous call (so
    any gap between calls works, not only gaps shorter than a wrap); the offset rig − device is
    the minimum of (t_call − device time) over the last ``window`` calls (the least-delayed
    observation; tracks drift between the two clocks). The result is never earlier than the
    previous result, and not later than ``t_call`` unless staying non-decreasing requires it
    (possible right after (re-)anchoring, by at most the latency of the anchoring call).

    If the device time disagrees with the elapsed rig time by more than ``tolerance`` s (timer
    stuck, reset, jumping, or wrapping at another period), the map re-anchors on this call. It
    gives up on the device timer and returns ``t_call`` from then on (``usable`` becomes False)
    after ``max_resets`` re-anchorings within ``reset_window`` s of rig time, or when, over at
    least ``rate_baseline`` s, the device timer runs at a rate differing from the rig clock's by
    more than ``rate_tolerance`` (relative). (Fluigent's simulated LineUP, for example, counts
    4 units per ms and wraps at 5120.)
    """

    def __init__(self, period_ms: int = 65536, window: int = 64, tolerance: float = 0.5,
                 max_resets: int = 3, reset_window: float = 60.0, rate_baseline: float = 2.0,
                 rate_tolerance: float = 0.1):
        self.period_ms = int(period_ms)
        self.window = int(window)
        self.tolerance = float(tolerance)
        self.max_resets = int(max_resets)
        self.reset_window = float(reset_window)
        self.rate_baseline = float(rate_baseline)
        self.rate_tolerance = float(rate_tolerance)
        self.usable = True
        self._resets: deque = deque()
        self._last_ms: int | None = None
        self._last_call = math.nan
        self._dev_ms = 0.0            # unwrapped device time of the last reading (ms)
        self._base = (0.0, math.nan)  # (device ms, rig s) at the last anchoring
        self._offsets: deque = deque(maxlen=self.window)
        self._last_t = -math.inf

    def _anchor(self, ms: int, t_call: float) -> None:
        self._last_ms = ms
        self._dev_ms = float(ms)
        self._base = (float(ms), t_call)
        self._offsets.clear()

    def _give_up(self, why: str) -> None:
        self.usable = False
        log.warning("device timestamps %s; using the rig clock for pressure readings", why)

    def map(self, ms: int, t_call: float) -> float:
        ms = int(ms) % self.period_ms
        if self.usable:
            self._follow(ms, t_call)
        if not self.usable:
            t = max(t_call, self._last_t)
            self._last_t = t
            return t
        dev_s = self._dev_ms / 1000.0
        self._offsets.append(t_call - dev_s)
        t = min(dev_s + min(self._offsets), t_call)
        t = max(t, self._last_t)
        self._last_t = t
        return t

    def _follow(self, ms: int, t_call: float) -> None:
        """Unwrap ``ms`` into the device time line, re-anchoring or giving up as documented."""
        if self._last_ms is None:
            self._anchor(ms, t_call)
            self._last_call = t_call
            return
        raw = (ms - self._last_ms) % self.period_ms
        elapsed_ms = (t_call - self._last_call) * 1000.0
        self._last_call = t_call
        wraps = max(0, round((elapsed_ms - raw) / self.period_ms))
        delta = raw + wraps * self.period_ms
        slack = 1000.0 * self.tolerance + 0.01 * max(elapsed_ms, 0.0)
        if abs(delta - elapsed_ms) > slack:
            self._resets.append(t_call)
            while self._resets and self._resets[0] < t_call - self.reset_window:
                self._resets.popleft()
            if len(self._resets) >= self.max_resets:
                self._give_up("disagree with the rig clock")
                return
            self._anchor(ms, t_call)
            return
        self._dev_ms += delta
        self._last_ms = ms
        base_ms, base_t = self._base
        span = t_call - base_t
        if span >= self.rate_baseline:
            ratio = (self._dev_ms - base_ms) / 1000.0 / span
            if abs(ratio - 1.0) > self.rate_tolerance:
                self._give_up(f"advance {ratio:.3g}x as fast as the rig clock")


class FluigentPressureController(PressureController):
    """One pressure channel of a Fluigent controller (see the module docstring).

    Args:
        name: device name (rig role).
        clock: the rig clock.
        channel: pressure channel index (default 0). With ``controller_serial`` it counts the
            pressure channels of that controller only; otherwise it is the SDK's global index.
        channel_id: the channel's unique ID (``indexID``) instead of ``channel``.
        controller_serial: use this controller's channels only (serial number as on its label;
            the session itself always initialises every instrument, see the module docstring).
        unit: the unit this channel uses in the SDK (``fgt_set_pressureUnit``; "mbar" default,
            any key of :data:`UNIT_TO_PA` in any case); the interface stays in Pa.
        limits: software limits [low, high] in Pa (default: the channel's range).
        min_interval: least time between two setpoints, s (LineUP refresh: 0.020).
        vent_tolerance: |p| in Pa below which ``vent()`` counts as done (default 1 % of the range
            span).
        vent_timeout: how long ``vent()`` waits for the pressure to come down, s.
        vent_on_close: set 0 Pa (without waiting) before closing the session.
        use_device_timestamp: time ``pressure()`` readings with the device timer (default True).
        rate: readings per second the run engine takes (default and at most
            ``1 / REFRESH_PERIOD`` = 50; ValueError above).
    """

    def __init__(self, name: str, *, clock: Clock, channel: int | None = None,
                 channel_id: int | None = None, controller_serial: int | None = None,
                 unit: str = "mbar", limits: list | tuple | None = None,
                 min_interval: float = 0.020, vent_tolerance: float | None = None,
                 vent_timeout: float = 3.0, vent_on_close: bool = True,
                 use_device_timestamp: bool = True, rate: float = 1.0 / REFRESH_PERIOD):
        self.name = name
        self._rate = check_reading_rate(rate, REFRESH_PERIOD, name)
        self._clock = clock
        if channel is not None and channel_id is not None:
            raise ValueError(f"{name}: give channel or channel_id, not both")
        # the channel's position (default 0), used when no channel_id is given
        self._channel = 0 if channel is None else integer(channel, "channel", name, minimum=0)
        self._channel_id = None if channel_id is None else integer(channel_id, "channel_id",
                                                                      name, minimum=0)
        self._controller_serial = (None if controller_serial is None
                                   else integer(controller_serial, "controller_serial", name,
                                                minimum=0))
        if str(unit).lower() not in UNIT_TO_PA:
            raise ValueError(f"{name}: unit must be one of {', '.join(UNIT_TO_PA)} (any case); "
                             f"got {unit!r}")
        self._unit = str(unit)
        self._uid: int | None = None
        if limits is not None:
            if len(limits) != 2:
                raise ValueError(f"{name}: limits must be [low, high] in Pa, got {limits!r}")
            limits = (finite(limits[0], "limits[0]", name), finite(limits[1], "limits[1]", name))
        self._wanted_limits = limits
        self._min_interval = finite(min_interval, "min_interval", name)
        self._vent_tolerance = (None if vent_tolerance is None
                                else finite(vent_tolerance, "vent_tolerance", name))
        self._vent_timeout = finite(vent_timeout, "vent_timeout", name)
        self._vent_on_close = bool(vent_on_close)
        self._use_timestamp = bool(use_device_timestamp)
        self._sdk: Any = None
        self._addr: int | None = None
        self._unit_in_force = ""         # as last read back from the SDK
        self._range = (math.nan, math.nan)
        self._limits = (math.nan, math.nan)
        self._sdk_limits = (math.nan, math.nan)  # Pa: the pair fgt_set_pressureLimit accepted
        self._setpoint = math.nan
        self._last_set = -math.inf
        self._connected = False
        self._timemap = DeviceTimestampMap()
        self._info: DeviceInfo | None = None

    # ------------------------------------------------------------------ helpers
    def _check(self, err: Any, what: str) -> None:
        _check(err, what, self.name)

    def _require(self) -> None:
        if not self._connected:
            raise NotReady("not connected", device=self.name)

    # ------------------------------------------------------------------ life cycle
    def connect(self) -> DeviceInfo:
        """Join the SDK session (the first device opens it), select and claim the channel, set
        its unit and check the SDK's conversion of it, read the range, set the limits and read
        the pressure once. Returns DeviceInfo: model ``"Fluigent <type>"``,
        serial = the channel's device (Flow EZ) serial, firmware ``"x.yy"``, extra =
        controller_serial, channel_index, channel_id, sdk_unit, range_Pa, limits_Pa,
        pressure_Pa, min_interval_s, sdk_version. Raises DeviceNotAvailable (SDK missing, no
        such channel, or a unit the SDK refuses or converts differently), DeviceError (the
        channel already belongs to another device), ConnectionLost (no instrument), and the
        mapped SDK errors."""
        if self._connected and self._info is not None:
            return self._info
        sdk = import_sdk(self.name)
        with SESSION.lock:
            SESSION.acquire(sdk, self)
            self._sdk = sdk
            try:
                info = self._open(sdk)
            except BaseException:
                self._sdk = None
                SESSION.release(self)
                self._uid = None
                raise
        self._connected = True
        self._info = info
        return info

    def _open(self, sdk: ModuleType) -> DeviceInfo:
        err, channels = sdk.fgt_get_pressureChannelsInfo(get_error=True)
        self._check(err, "listing pressure channels")
        chan = self._select(channels)
        self._addr = int(chan.indexID) if self._channel_id is not None else int(chan.index)
        SESSION.claim(int(chan.indexID), self.name)
        self._uid = int(chan.indexID)
        self._range = self._set_channel_unit(sdk)
        self._connected = True          # set_limits needs the channel
        try:
            self.set_limits(*(self._wanted_limits or self._range))
            t, p = self.pressure()
        finally:
            self._connected = False
        fw = int(getattr(chan, "firmware", 0) or 0)
        return DeviceInfo(
            name=self.name, model=f"Fluigent {chan.InstrType}", serial=str(chan.DeviceSN),
            firmware=f"{fw >> 8:x}.{fw & 0xFF:02x}",
            extra={"controller_serial": int(chan.ControllerSN), "channel_index": int(chan.index),
                   "channel_id": int(chan.indexID), "sdk_unit": self._unit_in_force,
                   "range_Pa": self._range, "limits_Pa": self._limits, "pressure_Pa": p,
                   "min_interval_s": self._min_interval,
                   "sdk_version": str(getattr(sdk, "__version__", ""))})

    def _range_in(self, sdk: ModuleType, unit: str) -> tuple[float, float]:
        """Set this channel's SDK unit to ``unit`` and read its range there (in that unit)."""
        self._check(sdk.fgt_set_pressureUnit(self._addr, unit),
                    f"setting the channel unit to {unit!r}")
        err, lo, hi = sdk.fgt_get_pressureRange(self._addr, get_error=True)
        self._check(err, f"reading the pressure range in {unit}")
        return float(lo), float(hi)

    def _set_channel_unit(self, sdk: ModuleType) -> tuple[float, float]:
        """Give the channel the configured unit and check that the SDK converts it as this
        driver does (its range read in Pa and in the unit must agree). Returns the range in Pa.
        DeviceNotAvailable when the SDK refuses the unit or converts it differently."""
        ref = self._range_in(sdk, "Pa")
        try:
            lo, hi = self._range_in(sdk, self._unit)
        except LimitExceeded as exc:        # Wrong_parameter: the SDK does not know the unit
            raise DeviceNotAvailable(f"the Fluigent SDK refuses the pressure unit "
                                     f"{self._unit!r} ({exc}); use one it accepts, e.g. mbar, "
                                     f"kPa, Pa, psi", device=self.name) from exc
        factor = self._factor()
        if self._unit_in_force.lower() != self._unit.lower():
            raise DeviceNotAvailable(f"the channel's unit reads back as "
                                     f"{self._unit_in_force!r} after setting {self._unit!r}",
                                     device=self.name)
        mine = (lo * factor, hi * factor)
        span = max(abs(ref[0]), abs(ref[1]))
        if not (math.isfinite(span) and span > 0 and ref[0] < ref[1]
                and all(abs(m - r) <= _UNIT_CHECK_RTOL * span for m, r in zip(mine, ref))):
            raise DeviceNotAvailable(
                f"cannot honour unit {self._unit!r}: the SDK gives the channel range as "
                f"{ref} Pa, but ({lo:g}, {hi:g}) {self._unit} converts to {mine} Pa with this "
                f"driver's factor {factor:g} Pa/{self._unit}", device=self.name)
        return ref

    def _factor(self) -> float:
        """Pa per SDK unit for this channel, from the unit in force as the SDK reports it now."""
        err, unit = self._sdk.fgt_get_pressureUnit(self._addr, get_error=True)
        self._check(err, "reading the channel unit")
        unit = str(unit).strip()
        factor = UNIT_TO_PA.get(unit.lower())
        if factor is None:
            raise ReplyError(f"channel reports unit {unit!r}, which this driver cannot "
                                f"convert to Pa (known: {', '.join(UNIT_TO_PA)})",
                                device=self.name)
        if self._connected and unit.lower() != self._unit_in_force.lower():
            log.warning("%s: the channel's SDK unit changed from %s to %s behind this driver; "
                        "converting with %s", self.name, self._unit_in_force, unit, unit)
        self._unit_in_force = unit
        return factor

    def _select(self, channels: Sequence[Any]) -> Any:
        """The SDK's channel record (``fgt_CHANNEL_INFO``) this device drives, by
        ``channel_id`` or by position ``channel`` (among ``controller_serial``'s channels when
        given); DeviceNotAvailable, listing the channels, when there is none."""
        listing = ", ".join(f"index {c.index} (ID {c.indexID}, controller {c.ControllerSN}, "
                            f"device {c.DeviceSN})" for c in channels) or "none"
        if self._channel_id is not None:
            found: Sequence[Any] = [c for c in channels if int(c.indexID) == self._channel_id]
            what = f"channel_id {self._channel_id}"
        else:
            pool: Sequence[Any] = channels if self._controller_serial is None else [
                c for c in channels if int(c.ControllerSN) == self._controller_serial]
            found = pool[self._channel:self._channel + 1]
            what = f"channel {self._channel}" + (
                f" of controller {self._controller_serial}" if self._controller_serial else "")
        if not found:
            raise DeviceNotAvailable(f"no pressure {what}; available: {listing}",
                                     device=self.name)
        return found[0]

    @property
    def connected(self) -> bool:
        return self._connected

    def close(self) -> None:
        """Vent without waiting (if ``vent_on_close``), release the session (the last device
        calls ``fgt_close``). Never raises; idempotent."""
        if not self._connected:
            return
        try:
            if self._vent_on_close and self._setpoint != 0.0:
                self._send(0.0)
        except Exception as exc:  # noqa: BLE001 - closing must reach fgt_close
            log.warning("%s: venting on close failed: %s", self.name, exc)
        finally:
            self._connected = False
            self._sdk = None
            SESSION.release(self)
            self._uid = None

    # ------------------------------------------------------------------ ranges and limits
    @property
    def pressure_range(self) -> tuple[float, float]:
        return self._range

    @property
    def limits(self) -> tuple[float, float]:
        return self._limits

    @property
    def setpoint(self) -> float:
        """Last accepted setpoint in Pa (NaN before the first one: the driver does not change
        the pressure at connect)."""
        return self._setpoint

    @property
    def rate(self) -> float:
        return self._rate

    @property
    def sdk_address(self) -> int | None:
        """The index or unique ID the SDK calls use."""
        return self._addr

    @property
    def sdk_channel_id(self) -> int | None:
        """The unique ID (``indexID``) of the channel this device owns while connected."""
        return self._uid

    def set_limits(self, low: float, high: float) -> None:
        """Software limits in Pa, enforced here and in the SDK (``fgt_set_pressureLimit``; the
        SDK's pair is widened to include 0 Pa so that ``vent()`` always works). ValueError if
        non-finite, low >= high, or outside ``pressure_range``."""
        self._require()
        low, high = self.checked_limits(low, high)
        lo, hi = self._range
        # The SDK's limits always include 0 Pa so that vent() can reach the safe state.
        sdk_low = max(min(low, 0.0), lo)
        sdk_high = min(max(high, 0.0), hi)
        with SESSION.lock:
            factor = self._factor()
            # The SDK checks the pair against its own range after converting it back from the
            # unit in force, with float32 rounding: keep a non-zero range end 1 ppm inside.
            err, rlo, rhi = self._sdk.fgt_get_pressureRange(self._addr, get_error=True)
            self._check(err, "reading the pressure range")
            rlo, rhi = float(rlo), float(rhi)
            eps = 1e-6 * (rhi - rlo)
            pair = (max(sdk_low / factor, rlo + (eps if rlo else 0.0)),
                    min(sdk_high / factor, rhi - (eps if rhi else 0.0)))
            err = self._sdk.fgt_set_pressureLimit(self._addr, *pair)
        self._check(err, "setting the pressure limits")
        self._limits = (low, high)
        self._sdk_limits = (pair[0] * factor, pair[1] * factor)

    # ------------------------------------------------------------------ pressure
    def set_pressure(self, p: float) -> None:
        """New setpoint in Pa. NaN/inf → ValueError; outside ``limits`` → LimitExceeded; in both
        cases nothing is sent and the old setpoint stays. Waits (rig clock) until
        ``min_interval`` has passed since the previous setpoint."""
        self._require()
        try:
            p = float(p)
        except (TypeError, ValueError):
            raise ValueError(f"{self.name}: setpoint must be a number, got {p!r}") from None
        if not math.isfinite(p):
            raise ValueError(f"{self.name}: setpoint must be finite, got {p}")
        lo, hi = self._limits
        if not lo <= p <= hi:
            raise LimitExceeded(f"setpoint {p:g} Pa outside the limits [{lo:g}, {hi:g}] Pa",
                                device=self.name)
        self._send(p)

    def _send(self, p: float) -> None:
        """Send setpoint ``p`` (Pa, inside the limits). Within 1 ppm of the span of a range end
        it is sent as the SDK's limit there (kept that much inside, see :meth:`set_limits`):
        the SDK refuses its own range end in some units and anything beyond its limit."""
        lo, hi = self._sdk_limits
        sent = min(max(p, lo), hi)
        with SESSION.lock:
            wait = self._last_set + self._min_interval - self._clock.now()
            if wait > 0:
                self._clock.sleep(wait)
            err = self._sdk.fgt_set_pressure(self._addr, sent / self._factor())
            self._last_set = self._clock.now()
        self._check(err, f"setting {p:g} Pa")
        self._setpoint = p

    def pressure(self) -> tuple[float, float]:
        """(rig time of the measurement in s, measured pressure in Pa). Raises the mapped SDK
        error (e.g. ConnectionLost when the instrument is gone)."""
        self._require()
        with SESSION.lock:
            factor = self._factor()
            t_before = self._clock.now()
            if self._use_timestamp:
                try:
                    err, p, ms = self._sdk.fgt_get_pressure(self._addr, include_timestamp=True,
                                                            get_error=True)
                except TypeError:        # an SDK without timestamps: use the rig clock
                    self._use_timestamp = False
            if not self._use_timestamp:
                err, p = self._sdk.fgt_get_pressure(self._addr, get_error=True)
                ms = None
            t_after = self._clock.now()
        self._check(err, "reading the pressure")
        t_call = 0.5 * (t_before + t_after)
        t = t_call if ms is None else self._timemap.map(ms, t_call)
        return t, float(p) * factor

    def vent(self) -> None:
        """Safe state: setpoint 0 Pa (allowed whatever the limits), then wait on the rig clock
        until |p| <= ``vent_tolerance``. DeviceTimeout if it does not come down within
        ``vent_timeout`` s (the 0 Pa setpoint stays)."""
        self._require()
        lo, hi = self._range
        if not lo <= 0.0 <= hi:
            raise LimitExceeded(f"0 Pa is outside the channel range ({lo}, {hi}) Pa",
                                device=self.name)
        self._send(0.0)
        tol = self._vent_tolerance if self._vent_tolerance is not None else 0.01 * (hi - lo)
        deadline = self._clock.now() + self._vent_timeout
        while True:
            _, p = self.pressure()
            if abs(p) <= tol:
                return
            if self._clock.now() >= deadline:
                raise DeviceTimeout(f"pressure still {p:g} Pa {self._vent_timeout:g} s after "
                                    f"venting (tolerance {tol:g} Pa)", device=self.name)
            self._clock.sleep(max(self._min_interval, 0.005))


#: rig-file settings of the ``fluigent`` back-end
SETTINGS: dict[str, Setting] = {
    "channel": Setting(kinds.whole(0), "pressure channel index"),
    "channel_id": Setting(kinds.whole(0), "pressure channel unique ID (instead of channel)"),
    "controller_serial": Setting(kinds.whole(0), "serial number of the Link to use"),
    "unit": Setting(kinds.text, "the channel's unit inside the SDK ('mbar', 'kPa', 'psi')"),
    "limits": Setting(kinds.window("pressure"), "software limits [low, high], Pa"),
    "min_interval": Setting(kinds.non_negative("time"), "time between setpoints, s"),
    "vent_tolerance": Setting(kinds.non_negative("pressure"), "vented when below, Pa"),
    "vent_timeout": Setting(kinds.positive("time"), "time for venting, s"),
    "vent_on_close": Setting(kinds.boolean, "vent when the rig closes"),
    "use_device_timestamp": Setting(kinds.boolean, "time-stamp readings with the device clock"),
    "rate": Setting(kinds.positive("frequency"), "pressure readings per second, S/s (at most "
                                            "50: the LineUP refreshes every 20 ms)"),
}


def build(name: str, settings: dict[str, Any], ctx: RigContext) -> FluigentPressureController:
    """Rig builder: ``[devices.pressure] backend = "fluigent"`` with the constructor's keyword
    settings (unknown ones → TypeError, reported by the rig builder). Needs a wall-time clock."""
    if getattr(ctx.clock, "virtual", False):
        raise RigConfigError(f"{ctx.source}: [devices.{name}] fluigent is real hardware and needs "
                             f"a monotonic (wall-time) rig clock, not a virtual one")
    return FluigentPressureController(name, clock=ctx.clock, **settings)
