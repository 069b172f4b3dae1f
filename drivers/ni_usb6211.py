"""NI USB-6211 load-cell reader (``ForceSensor``) through NI's ``nidaqmx`` package.

Signal chain (3D rig): Futek LSB210 load cell → CSG110 amplifier (±10 V out) → low-pass filter →
USB-6211 analog input. Force in N = ``calibration`` (N/V) × (V − ``offset``) (V); the N/V
comes from the load-cell settings or a calibration file (:mod:`drivers.load_cell`).

Acquisition design
------------------
* One DAQmx task with one voltage channel (``Dev1/ai0``, differential by default, range ±10 V by
  default), hardware-timed by the device's sample clock in continuous mode.
* A dedicated **reader thread** calls ``AnalogSingleChannelReader.read_many_sample`` for exactly
  ``block_size`` samples at a time into a freshly allocated float64 array (allocated *before*
  the read, so DAQmx writes straight into it; the array then becomes the block's ``raw`` and is
  never reused, so a consumer may keep blocks as long as it likes). Blocks go to the runner
  through a bounded ``queue.Queue``.

  Why a blocking reader thread rather than the every-N-samples callback: the callback runs on a
  DAQmx driver thread, must return quickly, cannot raise to anybody (an error inside it is only
  printed), must be registered before ``start()`` and needs the buffer to be a multiple of N.
  With a plain thread that blocks in ``read_many_sample``, every DAQmx error (overflow, timeout,
  unplugged) arrives as an exception *in our thread* together with ``samps_per_chan_read``, so
  the samples read before the failure can be delivered and the error handed on, in order, through
  the same queue. It is also what the test double can drive deterministically.
* The sample clock runs at the rate DAQmx *coerces* the request to (its timebase, 20 MHz on the
  USB-6211, divided by an integer): after configuring the timing the driver reads
  ``task.timing.samp_clk_rate`` back, refuses the configuration (LimitExceeded naming the
  achievable rate) when it differs from the requested one by more than ``rate_tolerance``
  (relative), and otherwise times samples with it. ``rate`` is that actual rate,
  ``requested_rate`` the one asked for; both are in the device report (run metadata).
* Sample ``k`` (counted from 0 at ``start()``) has time ``t0 + k / rate`` on the rig clock, where
  ``t0`` is the rig clock reading at the moment ``start_task`` ran (midpoint of the call). The
  spacing is exact (hardware sample clock); the absolute ``t0`` is uncertain by about half the
  ``start`` call duration plus one sample period (typically ~1 ms on USB).
* Sized for 250 kS/s (the device's aggregate maximum): the default block is 0.1 s of samples
  (10 DAQmx reads per second whatever the rate), the DAQmx buffer holds at least 5 s (and at least
  DAQmx's own minimum for the rate), and the queue holds about 2 s of blocks. At 250 kS/s that is
  25 000-sample reads, a 1.25 MS host buffer (2.5 MB of raw 16-bit data) and a few MB of queued
  float64 blocks.
* Back-pressure: if the runner stops reading, the queue fills, the reader thread waits on the
  queue and the DAQmx buffer fills; when it overflows DAQmx reports -200279 at the next read. The
  runner then receives every block read before the loss (the last one possibly shorter than
  ``block_size``: the samples DAQmx returned before it failed) and *then* ``BufferOverflow`` with
  ``samples_kept`` = number of samples delivered since ``start()`` (= index of the first lost
  sample). Reader-side failures are sticky: every later ``read()`` raises the same error until
  ``stop()``/``start()``.

Errors (DAQmx code → :mod:`drivers.errors`)
-------------------------------------------
``-200279`` samples no longer available, ``-200010``/``-200361``/``-209829`` input FIFO overflow
(the three codes DAQmx versions have used for it), ``-200222``/``-200613``/``-200283``/``-200714``
acquisition stopped to prevent an input or intermediate buffer overwrite / transfer too slow →
``BufferOverflow`` (every acquisition code of ``nidaqmx.error_codes.DAQmxErrors`` that means
samples were lost; the tests check the list against that enum);
``-200284`` read timeout → ``DeviceTimeout``; ``-201003`` device cannot be accessed (unplugged)
→ ``ConnectionLost``; ``-200170`` physical channel does not exist, ``-200220`` no such device →
``DeviceNotAvailable``; ``-200022`` resource already reserved → ``NotReady``; ``-200077``
unsupported value → ``LimitExceeded``; any other DAQmx error → ``DeviceError`` with its code.
A missing NI-DAQmx C runtime (``nidaqmx.errors.DaqNotFoundError``) or a missing ``nidaqmx``
package → ``DeviceNotAvailable`` saying what to install.

``nidaqmx`` is imported only inside this back-end's methods (never at module import), so a rig
without this device never imports it. The version used and tested is pinned in pyproject
(``nidaqmx==1.7.0``); only its public API is used here.

The rig clock must be wall time (``MonotonicClock``): the sample clock is real hardware.
"""
from __future__ import annotations

import logging
import math
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any, TypeVar

import numpy as np

from core import settings as kinds
from core.settings import Setting

from .clock import Clock
from .errors import (
    BufferOverflow,
    ConnectionLost,
    DeviceError,
    DeviceNotAvailable,
    DeviceTimeout,
    LimitExceeded,
    NotReady,
)
from .interfaces import DeviceInfo, ForceSensor, SampleBlock
from .load_cell import LOAD_CELL_SETTINGS, LoadCellCalibration
from .rig import RigConfigError, RigContext
from .settings import finite, integer, positive

log = logging.getLogger(__name__)

_T = TypeVar("_T")

#: Input ranges of the USB-6211 (±V), smallest first.
USB6211_RANGES = (0.2, 1.0, 5.0, 10.0)
#: Aggregate analog-input rate of the USB-6211 (S/s); also the single-channel maximum.
USB6211_MAX_RATE = 250_000.0
#: Terminal configurations the USB-6211 supports (names of nidaqmx.constants.TerminalConfiguration).
TERMINAL_CONFIGS = ("DIFF", "RSE", "NRSE")

_INSTALL_HINT = (
    "Install NI-DAQmx (the C runtime) for this OS: on Linux `python -m nidaqmx installdriver` "
    "or NI's ni-daqmx packages from NI's Linux driver repository; on Windows the NI-DAQmx "
    "installer. `--rig sim-3d` runs everything without hardware.")

_FIFO_OVERFLOW = ("samples lost: input FIFO overflow, the USB transfer could not keep up with "
                  "the sample rate (lower the rate or the USB load)")
_STOPPED_TO_PREVENT_OVERWRITE = ("samples lost: acquisition stopped to prevent an input buffer "
                                 "overwrite")

#: DAQmx error code -> (exception class, what it means for the user); every code is a member of
#: ``nidaqmx.error_codes.DAQmxErrors`` (tests/test_ni_usb6211.py checks it)
DAQMX_ERRORS: dict[int, tuple[type[DeviceError], str]] = {
    -200279: (BufferOverflow, "samples lost: the application fell behind and the DAQmx buffer "
                              "was overwritten (read faster, or enlarge buffer_size)"),
    -200010: (BufferOverflow, _FIFO_OVERFLOW),        # INPUT_FIFO_OVERFLOW (older DAQmx)
    -200361: (BufferOverflow, _FIFO_OVERFLOW),        # INPUT_FIFO_OVERFLOW_2
    -209829: (BufferOverflow, _FIFO_OVERFLOW),        # INPUT_FIFO_OVERFLOW_3
    -200222: (BufferOverflow, _STOPPED_TO_PREVENT_OVERWRITE),
    -200613: (BufferOverflow, _STOPPED_TO_PREVENT_OVERWRITE),  # ..._ONE_DATA_XFER_MECH
    -200283: (BufferOverflow, "samples lost: acquisition stopped to prevent an intermediate "
                              "buffer overflow"),
    -200714: (BufferOverflow, "samples lost: the driver could not transfer data fast enough"),
    -200284: (DeviceTimeout, "no samples arrived within the read timeout (sample clock running?)"),
    -201003: (ConnectionLost, "the device cannot be accessed: unplugged or powered off?"),
    -200170: (DeviceNotAvailable, "the physical channel does not exist on this device (check "
                                  "`channel` in the rig file)"),
    -200220: (DeviceNotAvailable, "no DAQmx device of this name (check the device name in NI MAX "
                                  "or `nidaqmx.system.System.local().devices`)"),
    -200022: (NotReady, "the device is reserved by another task or program (close NI MAX test "
                        "panels and other programs using it)"),
    -200077: (LimitExceeded, "a requested value is not supported by the device"),
}


def map_daqmx_error(exc: BaseException, device: str, *, samples_kept: int = 0) -> DeviceError:
    """Translate a ``nidaqmx.errors.DaqError`` (or anything else) into :mod:`drivers.errors`.

    Args:
        exc: the exception raised by nidaqmx.
        device: device name for the message.
        samples_kept: for overflow errors, samples delivered before the loss.
    Returns: the DeviceError to raise (the vendor code and DAQmx error name attached).
    """
    code = getattr(exc, "error_code", None)
    if code is None:
        return DeviceError(f"unexpected error from nidaqmx: {exc!r}", device=device)
    code = int(code)
    etype = getattr(exc, "error_type", None)
    vendor = getattr(etype, "name", "") if etype is not None else ""
    cls, meaning = DAQMX_ERRORS.get(code, (DeviceError, "DAQmx error"))
    first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    msg = f"{meaning}; DAQmx says: {first_line}" if first_line else meaning
    if cls is BufferOverflow:
        return BufferOverflow(msg, samples_kept=samples_kept, device=device, code=code,
                              vendor_text=vendor)
    return cls(msg, device=device, code=code, vendor_text=vendor)


def _daqmx_min_buffer(rate: float) -> int:
    """DAQmx's minimum continuous input buffer (samples per channel) for a sample rate (S/s)."""
    if rate <= 100:
        return 1_000
    if rate <= 10_000:
        return 10_000
    if rate <= 1_000_000:
        return 100_000
    return 1_000_000


@dataclass(frozen=True)
class _TaskConfig:
    channel: str
    terminal_config: str
    v_range: float
    rate: float
    buffer_size: int


class NIUSB6211ForceSensor(LoadCellCalibration, ForceSensor):
    """Load cell on an NI USB-6211 analog input (see the module docstring for the design).

    Args:
        name: device name (rig role), used in error messages.
        clock: the rig clock (wall time).
        channel: physical channel, ``"Dev1/ai0"`` (or ``"ai0"`` together with ``device``).
        device: DAQmx device name used when ``channel`` has no device part (default ``"Dev1"``).
        terminal_config: ``"DIFF"`` (default; pair ai0/ai8 is ``ai0``), ``"RSE"`` or ``"NRSE"``.
        v_range: input range ±V (default 10). The USB-6211 has ±0.2/1/5/10 V; DAQmx uses the
            smallest of these that covers ±v_range.
        rate: requested sample rate in S/s (default 1000; at most 250 000 or the device's
            reported maximum).
        rate_tolerance: largest relative difference between the requested rate and the one
            DAQmx can run (read back after configuring) that is accepted (default 1e-3);
            beyond it the configuration is refused with the achievable rate in the message.
        block_size: samples per block (default: 0.1 s worth, at least 1).
        buffer_size: DAQmx input buffer in samples (default: max(5 s, 4 blocks, DAQmx minimum));
            an explicit value must hold at least 2 blocks.
        calibration, capacity, sensitivity, sensitivity_unit, excitation, amplifier_gain,
            calibration_file, calibration_max_age: the load cell (see :mod:`drivers.load_cell`):
            the N/V in use comes from ``calibration_file`` when given, else from the nominal
            sensitivity; non-zero (negative flips the sign so that compression is positive).
        offset: tare offset in V (default 0).
        amplifier_output: ±V the amplifier can put out (CSG110: 10 V). ``v_range`` must cover
            it, otherwise large forces would clip silently → LimitExceeded.
        queue_seconds: how much data (s) the block queue holds before the reader waits.
        read_timeout: extra seconds the reader thread waits for a block beyond its duration.
    Raises: ValueError / LimitExceeded for bad settings (at construction, so ``rig check``
        reports them before touching hardware).
    """

    def __init__(self, name: str, *, clock: Clock, calibration: float | None = None,
                 capacity: float | None = None, sensitivity: float | None = None,
                 sensitivity_unit: str | None = None, excitation: float | None = None,
                 amplifier_gain: float | None = None, calibration_file: str | None = None,
                 calibration_max_age: float | None = None,
                 channel: str = "Dev1/ai0", device: str = "Dev1", terminal_config: str = "DIFF",
                 v_range: float = 10.0, rate: float = 1000.0, block_size: int | None = None,
                 buffer_size: int | None = None, offset: float = 0.0,
                 amplifier_output: float = 10.0, queue_seconds: float = 2.0,
                 read_timeout: float = 2.0, rate_tolerance: float = 1e-3):
        self.name = name
        self._clock = clock
        # runtime state (set first: configure() checks _thread)
        self._nidaqmx: SimpleNamespace | None = None   # the imported modules (see _import)
        self._task: Any = None
        self._task_config: _TaskConfig | None = None
        self._connected = False
        self._thread: threading.Thread | None = None
        self._stop_event = threading.Event()
        self._queue: queue.Queue[SampleBlock | DeviceError] | None = None
        self._failure: DeviceError | None = None
        self._t0 = math.nan
        self._clipped = 0
        self._info: DeviceInfo | None = None
        channel = str(channel)
        self._channel = channel if "/" in channel else f"{device}/{channel}"
        self._device_name = self._channel.split("/", 1)[0]
        tc = str(terminal_config).upper()
        if tc in ("DIFFERENTIAL",):
            tc = "DIFF"
        if tc not in TERMINAL_CONFIGS:
            raise ValueError(f"{name}: terminal_config must be one of {', '.join(TERMINAL_CONFIGS)}"
                             f", got {terminal_config!r}")
        self._terminal_config = tc
        self._amplifier_output = positive(amplifier_output, "amplifier_output", name)
        self._explicit_buffer = None if buffer_size is None else integer(buffer_size, "buffer_size",
                                                                       name)
        self._queue_seconds = positive(queue_seconds, "queue_seconds", name)
        self._read_timeout = positive(read_timeout, "read_timeout", name)
        self._rate_tolerance = positive(rate_tolerance, "rate_tolerance", name)
        self._actual_rate = math.nan     # read back from DAQmx once a task is configured
        self._max_rate = USB6211_MAX_RATE
        self._ranges: tuple[float, ...] = USB6211_RANGES
        self._rate = self._v_range = self._calibration = self._offset = math.nan
        self._reader = None
        self._block_size = 0
        cal = self._setup_load_cell(
            name, capacity=capacity, sensitivity=sensitivity, sensitivity_unit=sensitivity_unit,
            excitation=excitation, amplifier_gain=amplifier_gain, calibration=calibration,
            calibration_file=calibration_file, calibration_max_age=calibration_max_age)
        rate_f = finite(rate, "rate", name)
        self.configure(rate=rate_f, block_size=(block_size if block_size is not None
                                                else max(1, int(round(rate_f / 10)))),
                       v_range=v_range, calibration=cal, offset=offset)
        reach = abs(self._calibration) * self.hardware_range
        if self.capacity is not None and reach < self.capacity * (1 - 1e-9):
            log.warning("%s: the ±%g V input range measures forces up to %.4g N only, below "
                        "the load cell's capacity %.4g N: larger forces clip (a force trip "
                        "above %.4g N cannot fire)", name, self.hardware_range, reach,
                        self.capacity, reach)

    # ------------------------------------------------------------------ configuration
    def configure(self, *, rate: float, block_size: int, v_range: float = 10.0,
                  calibration: float | None = None, offset: float | None = None) -> None:
        """Set rate (S/s), block size (samples), range ±``v_range`` V, calibration (N/V) and tare
        offset (V); ``None`` keeps the current calibration/offset. Validates everything before
        changing anything. Raises NotReady while running, ValueError for malformed values,
        LimitExceeded for values the device or the amplifier cannot honour."""
        if self._thread is not None:
            raise NotReady("configure() only while stopped", device=self.name)
        name = self.name
        rate = finite(rate, "rate", name)
        if rate == self._actual_rate:    # configure(rate=self.rate, ...): keep the request
            rate = self._rate
        if rate <= 0:
            raise ValueError(f"{name}: rate must be > 0 S/s, got {rate}")
        if rate > self._max_rate:
            raise LimitExceeded(f"rate {rate:g} S/s above the device maximum "
                                f"{self._max_rate:g} S/s", device=name)
        block_size = integer(block_size, "block_size", name)
        v_range = positive(v_range, "v_range", name)
        if v_range > max(self._ranges) * (1 + 1e-12):
            raise LimitExceeded(f"v_range ±{v_range:g} V beyond the largest input range "
                                f"±{max(self._ranges):g} V", device=name)
        if v_range < self._amplifier_output * (1 - 1e-12):
            raise LimitExceeded(
                f"input range ±{v_range:g} V does not cover the amplifier output "
                f"±{self._amplifier_output:g} V: large forces would clip. Use v_range >= "
                f"{self._amplifier_output:g} or set amplifier_output to the amplifier's actual "
                f"output range", device=name)
        cal = self._calibration if calibration is None else finite(calibration, "calibration",
                                                                     name)
        if not math.isfinite(cal) or cal == 0:
            raise ValueError(f"{name}: calibration (N/V) must be finite and non-zero, got {cal}")
        off = self._offset if offset is None else finite(offset, "offset", name)
        if not math.isfinite(off):
            off = 0.0
        if abs(off) > v_range:
            raise LimitExceeded(f"tare offset {off:g} V outside the input range ±{v_range:g} V",
                                device=name)
        if self._explicit_buffer is not None and self._explicit_buffer < 2 * block_size:
            raise ValueError(f"{name}: buffer_size {self._explicit_buffer} must hold at least two "
                             f"blocks of {block_size}")
        self._rate, self._block_size, self._v_range = rate, block_size, v_range
        self._calibration, self._offset = float(cal), float(off)

    @property
    def rate(self) -> float:
        """The sample rate in S/s: the one DAQmx runs (read back) once the task is configured
        for the current request, else the requested one."""
        if self._task_config is not None and self._task_config.rate == self._rate:
            return self._actual_rate
        return self._rate

    @property
    def requested_rate(self) -> float:
        """The sample rate asked for (S/s), before DAQmx's coercion."""
        return self._rate

    @property
    def block_size(self) -> int:
        return self._block_size

    @property
    def v_range(self) -> float:
        return self._v_range

    @property
    def hardware_range(self) -> float:
        """The device range (±V) DAQmx selects for ``v_range``."""
        return min(r for r in self._ranges if r >= self._v_range * (1 - 1e-12))

    @property
    def calibration(self) -> float:
        return self._calibration

    @property
    def offset(self) -> float:
        return self._offset

    @property
    def channel(self) -> str:
        return self._channel

    @property
    def buffer_size(self) -> int:
        """DAQmx input buffer size in samples for the current rate and block size."""
        if self._explicit_buffer is not None:
            return self._explicit_buffer
        return max(_daqmx_min_buffer(self._rate), 4 * self._block_size,
                   int(math.ceil(5.0 * self._rate)))

    @property
    def queue_blocks(self) -> int:
        """Capacity of the block queue (blocks)."""
        return max(4, int(math.ceil(self._queue_seconds * self._rate / self._block_size)))

    @property
    def connected(self) -> bool:
        return self._connected

    @property
    def running(self) -> bool:
        return self._thread is not None

    @property
    def t0(self) -> float:
        """Rig time (s) of sample 0 of the current/last acquisition (NaN before any start)."""
        return self._t0

    @property
    def clipped_samples(self) -> int:
        """Samples since ``start()`` at or beyond 99.9 % of the hardware range (clipping)."""
        return self._clipped

    # ------------------------------------------------------------------ life cycle
    def _import(self) -> SimpleNamespace:
        """The nidaqmx modules (``nidaqmx``, ``constants``, ``errors``, ``readers``,
        ``system``), imported on first use; DeviceNotAvailable when nidaqmx is missing."""
        if self._nidaqmx is not None:
            return self._nidaqmx
        try:
            import nidaqmx
            import nidaqmx.constants
            import nidaqmx.errors
            import nidaqmx.stream_readers
            import nidaqmx.system
        except ImportError as exc:
            raise DeviceNotAvailable(
                f"the nidaqmx Python package is not installed ({exc}); install it with "
                f"`pip install 'softrig[ni]'` (pins nidaqmx==1.7.0), then NI-DAQmx itself. "
                f"{_INSTALL_HINT}", device=self.name) from exc
        self._nidaqmx = SimpleNamespace(nidaqmx=nidaqmx, constants=nidaqmx.constants,
                                        errors=nidaqmx.errors,
                                        readers=nidaqmx.stream_readers, system=nidaqmx.system)
        return self._nidaqmx

    def _call(self, what: str, fn: Callable[..., _T], *args: Any, **kwargs: Any) -> _T:
        """Run a nidaqmx call, translating its failures."""
        ni = self._import()
        try:
            return fn(*args, **kwargs)
        except ni.errors.DaqNotFoundError as exc:
            raise DeviceNotAvailable(f"NI-DAQmx runtime not found ({exc}). {_INSTALL_HINT}",
                                     device=self.name) from exc
        except ni.errors.DaqError as exc:
            err = map_daqmx_error(exc, self.name)
            err.args = (f"{err.args[0]} [while {what}]",)
            raise err from exc

    def connect(self) -> DeviceInfo:
        """Find the device, read its identity and ranges, create, configure and commit the task
        (which reserves the device). Returns DeviceInfo: model = product type (``USB-6211``),
        serial = hex serial number, extra = channel, terminal_config, v_range_V,
        hardware_range_V, device_ranges_V, max_rate_Sps, rate_Sps (actual), requested_rate_Sps,
        block_size, buffer_size,
        calibration_N_per_V, offset_V, amplifier_output_V, simulated (NI's simulated device).
        Raises DeviceNotAvailable (no nidaqmx / no runtime / no such device or channel),
        NotReady (reserved by someone else), ConnectionLost, LimitExceeded."""
        if self._connected and self._info is not None:
            return self._info
        ni = self._import()
        dev = self._call("opening the device", ni.system.Device, self._device_name)
        product = self._call("reading the product type", lambda: dev.product_type)
        serial = self._call("reading the serial number", lambda: dev.serial_num)
        ranges = self._optional(lambda: dev.ai_voltage_rngs)
        max_rate = self._optional(lambda: dev.ai_max_single_chan_rate)
        simulated = self._optional(lambda: dev.is_simulated)
        if ranges:
            highs = sorted({abs(float(v)) for v in ranges if float(v) > 0})
            if highs:
                self._ranges = tuple(highs)
        if max_rate:
            self._max_rate = min(USB6211_MAX_RATE, float(max_rate))
        try:
            # re-validate the current settings against what the device reports
            self.configure(rate=self._rate, block_size=self._block_size, v_range=self._v_range,
                           calibration=self._calibration, offset=self._offset)
            self._build_task()
        except BaseException:
            self._close_task()
            raise
        serial_text = f"{int(serial):X}" if serial else ""
        self._report_calibration(serial_text)
        if product and "6211" not in str(product):
            log.warning("%s: device %s is a %s, not a USB-6211", self.name, self._device_name,
                        product)
        self._connected = True
        self._info = DeviceInfo(
            name=self.name, model=str(product), serial=serial_text,
            firmware="",
            extra={"channel": self._channel, "terminal_config": self._terminal_config,
                   "v_range_V": self._v_range, "hardware_range_V": self.hardware_range,
                   "device_ranges_V": list(self._ranges), "max_rate_Sps": self._max_rate,
                   "rate_Sps": self.rate, "requested_rate_Sps": self._rate,
                   "block_size": self._block_size,
                   "buffer_size": self.buffer_size, "calibration_N_per_V": self._calibration,
                   "offset_V": self._offset, "amplifier_output_V": self._amplifier_output,
                   "simulated": bool(simulated)})
        return self._info

    def _optional(self, fn: Callable[[], _T]) -> _T | None:
        """Read an informative device property; unsupported → None, real faults raise."""
        ni = self._import()
        try:
            return fn()
        except ni.errors.DaqError as exc:
            err = map_daqmx_error(exc, self.name)
            if isinstance(err, (ConnectionLost, DeviceNotAvailable)):
                raise err from exc
            return None

    def _wanted_config(self) -> _TaskConfig:
        return _TaskConfig(self._channel, self._terminal_config, self._v_range, self._rate,
                           self.buffer_size)

    def _build_task(self) -> None:
        """(Re)create the DAQmx task for the current settings and commit it."""
        ni = self._import()
        self._close_task()
        cfg = self._wanted_config()
        task = self._call("creating the task", ni.nidaqmx.Task)
        self._task = task
        c = ni.constants
        self._call("creating the channel", task.ai_channels.add_ai_voltage_chan, cfg.channel,
                   terminal_config=getattr(c.TerminalConfiguration, cfg.terminal_config),
                   min_val=-cfg.v_range, max_val=cfg.v_range, units=c.VoltageUnits.VOLTS)
        self._call("configuring the sample clock", task.timing.cfg_samp_clk_timing, cfg.rate,
                   active_edge=c.Edge.RISING, sample_mode=c.AcquisitionType.CONTINUOUS,
                   samps_per_chan=cfg.buffer_size)
        actual = float(self._call("reading the sample-clock rate back",
                                  lambda: task.timing.samp_clk_rate))
        if not (math.isfinite(actual) and actual > 0
                and abs(actual - cfg.rate) <= self._rate_tolerance * cfg.rate):
            raise LimitExceeded(
                f"the device cannot sample at {cfg.rate:g} S/s: DAQmx runs its sample clock "
                f"at {actual:.10g} S/s for that request (relative difference "
                f"{abs(actual - cfg.rate) / cfg.rate:.2g} > rate_tolerance "
                f"{self._rate_tolerance:g}); request rate = {actual:.10g}",
                device=self.name)
        self._actual_rate = actual
        # In continuous mode samps_per_chan only sets a lower bound; set the buffer exactly.
        self._call("setting the buffer size", setattr, task.in_stream, "input_buf_size",
                   cfg.buffer_size)
        self._call("committing the task", task.control, c.TaskMode.TASK_COMMIT)
        self._reader = ni.readers.AnalogSingleChannelReader(task.in_stream)
        self._task_config = cfg

    def _close_task(self) -> None:
        task, self._task, self._task_config = self._task, None, None
        if task is not None:
            try:
                task.close()
            except Exception as exc:  # noqa: BLE001 - releasing must not fail
                log.debug("%s: closing the DAQmx task failed: %s", self.name, exc)

    def start(self) -> None:
        """Start continuous acquisition (reconfiguring the task if settings changed). Sample k
        has rig time ``t0 + k / rate``. Raises NotReady when not connected or already running,
        and the mapped DAQmx errors (e.g. NotReady for a reserved device)."""
        if not self._connected:
            raise NotReady("start() before connect()", device=self.name)
        if self._thread is not None:
            raise NotReady("already running; stop() first", device=self.name)
        if self._task is None or self._task_config != self._wanted_config():
            self._build_task()
        self._queue = queue.Queue(maxsize=self.queue_blocks)
        self._stop_event = threading.Event()
        self._failure = None
        self._clipped = 0
        t_before = self._clock.now()
        self._call("starting the task", self._task.start)
        t_after = self._clock.now()
        self._t0 = 0.5 * (t_before + t_after)
        self._thread = threading.Thread(target=self._reader_loop, name=f"{self.name}-daqmx-reader",
                                        args=(self._queue, self._stop_event, self._reader,
                                              self._t0, self.rate, self._block_size,
                                              self._calibration, self._offset),
                                        daemon=True)
        self._thread.start()

    def _reader_loop(self, q: queue.Queue[SampleBlock | DeviceError], stop: threading.Event,
                     reader: Any, t0: float, rate: float, n: int, cal: float,
                     off: float) -> None:
        """Reader thread: DAQmx → blocks (and finally at most one error) on ``q``.

        ``reader`` is nidaqmx's ``AnalogSingleChannelReader`` on the task (untyped vendor
        object); ``t0`` (s) the rig time of sample 0, ``rate`` (S/s), ``n`` samples per block,
        volts → newtons by ``cal`` (N/V) after subtracting ``off`` (V)."""
        ni = self._import()          # imported by connect(): the modules in use
        timeout = n / rate + self._read_timeout
        clip_level = 0.999 * self.hardware_range
        k = 0
        warned = False

        def emit(item: SampleBlock | DeviceError) -> bool:
            while not stop.is_set():
                try:
                    q.put(item, timeout=0.05)
                    return True
                except queue.Full:
                    continue
            return False

        def block(raw: np.ndarray) -> SampleBlock:
            nonlocal k, warned
            m = raw.shape[0]
            t = t0 + (k + np.arange(m, dtype=np.float64)) / rate
            clipped = int(np.count_nonzero(np.abs(raw) >= clip_level))
            if clipped:
                self._clipped += clipped
                if not warned:
                    log.warning("%s: %d samples at the ±%g V rail: the signal clips", self.name,
                                clipped, self.hardware_range)
                    warned = True
            k += m
            return SampleBlock(t=t, values=cal * (raw - off), raw=raw)

        while not stop.is_set():
            buf = np.empty(n, dtype=np.float64)
            try:
                got = reader.read_many_sample(buf, number_of_samples_per_channel=n,
                                              timeout=timeout)
            except Exception as exc:  # noqa: BLE001 - every failure goes to the consumer
                if stop.is_set():
                    return          # stop() aborted the read: not a failure
                partial = int(getattr(exc, "samps_per_chan_read", 0) or 0)
                if 0 < partial <= n:
                    if not emit(block(buf[:partial].copy())):
                        return
                if isinstance(exc, ni.errors.DaqError):
                    err = map_daqmx_error(exc, self.name, samples_kept=k)
                else:
                    err = DeviceError(f"reader thread failed: {exc!r}", device=self.name)
                err.__cause__ = exc
                emit(err)
                return
            got = int(got)
            if got <= 0:
                continue
            if not emit(block(buf if got == n else buf[:got].copy())):
                return

    def read(self, timeout: float = 10.0, blocks: int = 1) -> SampleBlock:
        """The next ``blocks`` blocks (``block_size`` samples each) as one, waiting up to
        ``timeout`` s for each; what the reader delivered before a failure comes first, the
        failure with the next call. Raises NotReady when not started, DeviceTimeout when no
        block arrives in time (acquisition continues), and — after all blocks read before
        it — the reader's failure: BufferOverflow (``samples_kept``), DeviceTimeout,
        ConnectionLost, … (sticky until ``stop()``)."""
        parts = [self._next_block(timeout)]
        while len(parts) < blocks and self._failure is None:
            try:
                parts.append(self._next_block(timeout))
            except DeviceError:
                break              # delivered below; the failure comes with the next call
        if len(parts) == 1:
            return parts[0]
        return SampleBlock(t=np.concatenate([b.t for b in parts]),
                           values=np.concatenate([b.values for b in parts]),
                           raw=np.concatenate([b.raw for b in parts]))

    def _next_block(self, timeout: float) -> SampleBlock:
        """One block of the reader thread's queue (see :meth:`read`)."""
        q = self._queue
        if self._thread is None or q is None:
            raise NotReady("read() while not started", device=self.name)
        if self._failure is not None and q.empty():
            raise self._failure
        try:
            item = q.get(timeout=max(0.0, float(timeout)))
        except queue.Empty:
            raise DeviceTimeout(f"no block within {timeout} s", device=self.name) from None
        if isinstance(item, DeviceError):
            self._failure = item
            raise item
        return item

    def stop(self) -> None:
        """Stop acquisition; safe when stopped. Queued blocks are discarded. Errors of the
        DAQmx stop call are raised only if the acquisition had not already failed."""
        thread = self._thread
        if thread is None:
            return
        self._stop_event.set()
        error = None
        if self._task is not None:
            try:
                self._call("stopping the task", self._task.stop)
            except DeviceError as exc:
                error = exc
        thread.join(timeout=self._block_size / self._rate + self._read_timeout + 1.0)
        if thread.is_alive():
            log.warning("%s: reader thread did not end", self.name)
        self._thread = None
        failed = self._failure is not None or self._queue_has_error()
        self._queue = None
        if error is not None and not failed:
            raise error

    def _queue_has_error(self) -> bool:
        q = self._queue
        if q is None:
            return False
        with q.mutex:
            return any(isinstance(item, DeviceError) for item in q.queue)

    def close(self) -> None:
        """Stop and release the task; never raises, idempotent."""
        try:
            self.stop()
        except Exception as exc:  # noqa: BLE001
            log.debug("%s: stop during close failed: %s", self.name, exc)
        self._close_task()
        self._connected = False


#: rig-file settings of the ``ni_usb6211`` back-end (a real cell must state its capacity)
SETTINGS: dict[str, Setting] = {
    **LOAD_CELL_SETTINGS,
    "capacity": Setting(kinds.positive("force"), "load-cell rated capacity, N: what a real cell "
                                           "can measure (required)", required=True),
    "channel": Setting(kinds.text, "physical channel ('Dev1/ai0')"),
    "device": Setting(kinds.text, "device name as in NI MAX ('Dev1')"),
    "terminal_config": Setting(kinds.choice("DIFF", "RSE", "NRSE", "PSEUDO_DIFF"),
                               "DIFF, RSE, NRSE or PSEUDO_DIFF"),
    "amplifier_output": Setting(kinds.positive("voltage"), "± full-scale amplifier output, V"),
    "queue_seconds": Setting(kinds.positive("time"), "reader queue length, s"),
    "read_timeout": Setting(kinds.positive("time"), "DAQ read timeout, s"),
    "rate_tolerance": Setting(kinds.positive("number"), "accepted relative difference between "
                                                   "the requested and the achievable rate"),
}


def build(name: str, settings: dict[str, Any], ctx: RigContext) -> NIUSB6211ForceSensor:
    """Rig builder: ``[devices.force] backend = "ni_usb6211"`` with the constructor's keyword
    settings. Unknown settings → TypeError (reported by the rig builder). A virtual rig clock
    is refused: this is real hardware."""
    if getattr(ctx.clock, "virtual", False):
        raise RigConfigError(f"{ctx.source}: [devices.{name}] ni_usb6211 is real hardware and "
                             f"needs a monotonic (wall-time) rig clock, not a virtual one")
    return NIUSB6211ForceSensor(name, clock=ctx.clock, **settings)
