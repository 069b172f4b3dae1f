"""A fake NI-DAQmx C layer for tests: the real ``nidaqmx`` package with only its interpreter
replaced.

``nidaqmx`` routes every C call through an *interpreter* object chosen by
``nidaqmx.utils._select_interpreter`` (the library interpreter wraps the C DLL, the gRPC one a
remote server). Patching that function to return :class:`FakeDAQmx` — an implementation of
``nidaqmx._base_interpreter.BaseInterpreter`` — lets ``Task``, the channel collections, timing,
``in_stream`` and ``AnalogSingleChannelReader`` run unmodified while the fake receives the
C-level calls, e.g. ``create_ai_voltage_chan(handle, 'Dev1/ai0', '', 10106, -10.0, 10.0, 10348,
'')``. That is private nidaqmx API, so the helper checks the pinned version (1.7.0) and this is
the only file that knows about it.

What the fake models (one simulated USB-6211 per device name):
* devices: product type, serial number, input ranges, maximum rate, 16 analog inputs; an unknown
  device name gives -200220, a channel beyond ai15 gives -200170;
* tasks: channels, sample-clock timing, buffer size, commit/start/stop/clear;
* sample-clock rate coercion as DAQmx does it (NI: "clock frequency coercion"): the clock is the
  device's ``timebase`` (M Series: 20 MHz) divided by an integer (32-bit), the divisor rounded
  down so the actual rate is the next achievable one at or above the request (the fake's
  assumption for the rounding direction); ``task.timing.samp_clk_rate`` reads the coerced rate
  back and the simulated samples are clocked at it. A rate above ``max_rate`` or needing a
  divisor beyond 32 bits gives -200077;
* a hardware sample clock: sample k of a running task is ``signal(k, k / rate)`` clipped to the
  channel range and quantised to 16 bits. With ``speed=None`` (default) samples are always
  available at once (fast tests). With ``speed=s`` the clock runs at s × the fake's time (wall
  time, or with ``manual_time=True`` a time that only :meth:`FakeDAQmx.advance` moves, so tests
  decide exactly how many samples exist and wait for events with :meth:`FakeDAQmx.wait_for`
  instead of sleeping): reads wait
  for their samples, time out (-200284, partial data) and, when the host stops reading for
  longer than the buffer lasts, the buffer is overwritten (-200279), like DAQmx;
* scripted faults: :meth:`FakeDAQmx.fail_at_sample` (a read that reaches sample k returns the
  samples before k and raises the code, as ``DaqReadError`` with ``samps_per_chan_read``),
  :meth:`FakeDAQmx.fail_call` (a named C function raises a code), :meth:`FakeDAQmx.unplug`
  (everything on the device then fails with -201003, also a read already waiting),
  :meth:`FakeDAQmx.stall` (the sample clock stops);
* ``stop_task``/``clear_task`` from another thread abort a waiting read with -201452
  (``OPERATION_ABORTED``).

Every call is recorded in :attr:`FakeDAQmx.calls` as ``(function_name, args)``, with numpy
arrays replaced by ``("ndarray", size)``. Calls to C functions the fake does not model raise
:class:`NotModelled` (an AssertionError), so a driver change that needs more of DAQmx fails
loudly instead of silently passing.
"""
from __future__ import annotations

import contextlib
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable
from unittest import mock

import nidaqmx
import nidaqmx.utils
import numpy as np
from nidaqmx._base_interpreter import BaseInterpreter
from nidaqmx.errors import DaqError, DaqNotFoundError, DaqReadError

PINNED_NIDAQMX = "1.7.0"
if nidaqmx.__version__ != PINNED_NIDAQMX:  # pragma: no cover - environment guard
    raise ImportError(f"tests/nidaqmx_fake.py is written against nidaqmx {PINNED_NIDAQMX}'s "
                      f"private interpreter API; installed is {nidaqmx.__version__}. Re-check "
                      f"nidaqmx/_base_interpreter.py and update the fake and the pin together.")

# attribute ids used by nidaqmx 1.7.0 (from its generated property code)
ATTR_TASK_NAME = 0x1276
ATTR_READ_NUM_CHANS = 0x217B
ATTR_READ_AVAIL_SAMP_PER_CHAN = 0x1223
ATTR_BUF_INPUT_BUF_SIZE = 0x186C
ATTR_DEV_PRODUCT_TYPE = 0x0631
ATTR_DEV_SERIAL_NUM = 0x0632
ATTR_DEV_AI_VOLTAGE_RNGS = 0x2990
ATTR_DEV_AI_MAX_SINGLE_CHAN_RATE = 0x298C
ATTR_DEV_IS_SIMULATED = 0x22CA
ATTR_SAMP_CLK_RATE = 0x1344

# constants as the C layer sees them
TERMINAL_DIFF, TERMINAL_RSE, TERMINAL_NRSE = 10106, 10083, 10078
VOLTS = 10348
EDGE_RISING = 10280
CONTINUOUS, FINITE = 10123, 10178
GROUP_BY_CHANNEL = 0

ERR_SAMPLES_NO_LONGER_AVAILABLE = -200279
ERR_FIFO_OVERFLOW = -200361
ERR_READ_TIMEOUT = -200284
ERR_DEVICE_GONE = -201003
ERR_NO_SUCH_CHANNEL = -200170
ERR_NO_SUCH_DEVICE = -200220
ERR_RESERVED = -200022
ERR_OPERATION_ABORTED = -201452
ERR_INVALID_VALUE = -200077

_MESSAGES = {
    ERR_SAMPLES_NO_LONGER_AVAILABLE: "The application is not able to keep up with the hardware "
    "acquisition. Attempted to read samples that are no longer available.",
    ERR_FIFO_OVERFLOW: "Onboard device memory overflow. Because of system and/or bus-bandwidth "
    "limitations, the driver could not read data from the device fast enough to keep up.",
    ERR_READ_TIMEOUT: "Some or all of the samples requested have not yet been acquired.",
    ERR_DEVICE_GONE: "Device cannot be accessed. Possible causes: device is no longer present "
    "in the system.",
    ERR_NO_SUCH_CHANNEL: "Physical channel specified does not exist on this device.",
    ERR_NO_SUCH_DEVICE: "Device identifier is invalid.",
    ERR_RESERVED: "The specified resource is reserved. The operation could not be completed.",
    ERR_OPERATION_ABORTED: "The operation was aborted.",
    ERR_INVALID_VALUE: "Requested value is not a supported value for this property.",
}


def coerce_rate(rate: float, timebase: float) -> float | None:
    """The sample-clock rate (S/s) DAQmx runs for a requested ``rate``: ``timebase / n`` with
    the integer divisor ``n = floor(timebase / rate)`` (at least 1, at most 2**32 - 1; None
    beyond). A rate that is already achievable comes back unchanged (relative slack 1e-12)."""
    n = math.floor(timebase / rate * (1 + 1e-12))
    if n > 2**32 - 1:
        return None
    return timebase / max(1, n)


class NotModelled(AssertionError):
    """The code under test called a DAQmx C function this fake does not model."""


def _describe(arg):
    if isinstance(arg, np.ndarray):
        return ("ndarray", int(arg.size))
    return arg


@dataclass
class FakeDevice:
    """A simulated DAQ device (defaults: a USB-6211)."""

    name: str = "Dev1"
    product_type: str = "USB-6211"
    serial: int = 0x1A2B3C4
    ranges: tuple = (-0.2, 0.2, -1.0, 1.0, -5.0, 5.0, -10.0, 10.0)
    max_rate: float = 250_000.0
    timebase: float = 20e6          # AI sample clock timebase (Hz), divided by an integer
    n_ai: int = 16
    simulated: bool = False
    present: bool = True
    reserved_by: int | None = None


@dataclass
class FakeChannel:
    physical: str
    terminal_config: int
    min_val: float
    max_val: float
    units: int


@dataclass
class FakeTask:
    handle: int
    name: str
    channels: list = field(default_factory=list)
    rate: float | None = None
    sample_mode: int | None = None
    samps_per_chan: int | None = None
    buffer_size: int | None = None
    committed: bool = False
    running: bool = False
    t_start: float = 0.0
    read_pos: int = 0          # samples consumed by the host
    stalled_at: int | None = None
    aborts: int = 0            # incremented by stop/clear: wakes a waiting read

    @property
    def device(self) -> str:
        return self.channels[0].physical.split("/")[0] if self.channels else ""


class _Unmodelled(BaseInterpreter):
    """Every abstract C function of BaseInterpreter, raising NotModelled (see below)."""


def _make_unmodelled(name):
    def method(self, *args, **kwargs):
        self._record(name, args)
        raise NotModelled(f"FakeDAQmx does not model DAQmx function {name}{args!r}")
    method.__name__ = name
    return method


for _name in BaseInterpreter.__abstractmethods__:
    setattr(_Unmodelled, _name, _make_unmodelled(_name))
_Unmodelled.__abstractmethods__ = frozenset()


class FakeDAQmx(_Unmodelled):
    """A fake DAQmx interpreter (see the module docstring).

    Args:
        signal: ``signal(k, t) -> volts`` for sample indices ``k`` (int64 array) and nominal
            times ``t = k / rate`` (s); default 0.25 V plus a 1 mV deterministic ripple.
        speed: None → samples available at once; a float → the sample clock runs at ``speed``
            × wall time.
        devices: the devices present (default one USB-6211 named ``Dev1``).
    """

    def __init__(self, signal: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
                 *, speed: float | None = None, devices: list[FakeDevice] | None = None,
                 manual_time: bool = False):
        self.signal = signal or (lambda k, t: 0.25 + 1e-3 * np.sin(0.1 * k))
        self.speed = speed
        self._manual = manual_time
        self._time = 0.0
        self.devices = {d.name: d for d in (devices or [FakeDevice()])}
        self.tasks: dict[int, FakeTask] = {}
        self.calls: list[tuple[str, tuple]] = []
        self._next_handle = 1
        self._cond = threading.Condition()
        self._sample_faults: list[tuple[int, int]] = []     # (sample index, code)
        self._call_faults: dict[str, list[int]] = {}
        self._last_created: str | None = None
        self._waiting = 0

    # ------------------------------------------------------------------ test controls
    def now(self) -> float:
        """The fake's time (s): wall time, or the manual time."""
        return self._time if self._manual else time.monotonic()

    def advance(self, dt: float) -> None:
        """Move the manual time on by ``dt`` s (waking waiting reads)."""
        assert self._manual, "advance() needs FakeDAQmx(manual_time=True)"
        with self._cond:
            self._time += float(dt)
            self._cond.notify_all()

    def wait_for(self, predicate: Callable[[], bool], timeout: float = 10.0) -> bool:
        """Wait (wall time, at most ``timeout`` s) until ``predicate()`` holds; it is checked
        after every change of the fake's state. Returns whether it holds."""
        with self._cond:
            return self._cond.wait_for(predicate, timeout=timeout)

    def reads_waiting(self) -> int:
        """How many read_analog_f64 calls are waiting for samples right now."""
        return self._waiting

    def fail_at_sample(self, k: int, code: int) -> None:
        """The read that would reach sample ``k`` returns samples < k and raises ``code``."""
        with self._cond:
            self._sample_faults.append((int(k), int(code)))
            self._sample_faults.sort()

    def fail_call(self, function: str, code: int, times: int = 1) -> None:
        """The next ``times`` calls of C function ``function`` raise DaqError(code)."""
        self._call_faults.setdefault(function, []).extend([int(code)] * times)

    def unplug(self, device: str = "Dev1") -> None:
        """The device disappears: every later call on it fails with -201003 (a waiting read
        too)."""
        with self._cond:
            self.devices[device].present = False
            self._cond.notify_all()

    def stall(self, handle: int | None = None) -> None:
        """Stop the sample clock of a running task (e.g. lost external clock)."""
        with self._cond:
            for task in self.tasks.values():
                if handle is None or task.handle == handle:
                    task.stalled_at = self._produced(task)

    def calls_of(self, name: str) -> list[tuple]:
        """Arguments of every recorded call of C function ``name``."""
        return [args for (n, args) in self.calls if n == name]

    @contextlib.contextmanager
    def installed(self):
        """Route nidaqmx through this fake for the duration of the ``with`` block."""
        def select(grpc_options=None, interpreter=None):
            return interpreter or self
        with mock.patch.object(nidaqmx.utils, "_select_interpreter", side_effect=select):
            yield self

    # ------------------------------------------------------------------ helpers
    def _record(self, name, args):
        self.calls.append((name, tuple(_describe(a) for a in args)))

    def _entry(self, name, *args):
        self._record(name, args)
        codes = self._call_faults.get(name)
        if codes:
            self._raise(codes.pop(0))

    @staticmethod
    def _raise(code, samps_read=None):
        msg = _MESSAGES.get(code, "fake DAQmx error")
        if samps_read is not None:
            raise DaqReadError(msg, code, samps_read)
        raise DaqError(msg, code)

    def _task(self, handle) -> FakeTask:
        try:
            return self.tasks[handle]
        except KeyError:
            self._raise(-200088)  # invalid task

    def _check_present(self, device: str):
        dev = self.devices.get(device)
        if dev is None:
            self._raise(ERR_NO_SUCH_DEVICE)
        if not dev.present:
            self._raise(ERR_DEVICE_GONE)
        return dev

    def _produced(self, task: FakeTask) -> int:
        """Samples the hardware has acquired since start (per channel)."""
        if self.speed is None:
            return 1 << 62
        n = int((self.now() - task.t_start) * self.speed * task.rate)
        if task.stalled_at is not None:
            n = min(n, task.stalled_at)
        return n

    def _samples(self, task: FakeTask, k0: int, n: int) -> np.ndarray:
        k = np.arange(k0, k0 + n, dtype=np.int64)
        v = np.asarray(self.signal(k, k / task.rate), dtype=np.float64)
        ch = task.channels[0]
        v = np.clip(v, ch.min_val, ch.max_val)
        span = max(abs(ch.min_val), abs(ch.max_val))
        hw = min(r for r in self.devices[task.device].ranges if r > 0 and r >= span - 1e-12)
        lsb = 2 * hw / 65536
        return np.round(v / lsb) * lsb

    # ------------------------------------------------------------------ modelled C functions
    @property
    def driver_version(self):
        return (23, 8, 0)

    def hash_task_handle(self, task_handle):
        return hash(task_handle)

    def create_task(self, session_name):
        self._entry("create_task", session_name)
        handle = self._next_handle
        self._next_handle += 1
        self.tasks[handle] = FakeTask(handle, session_name or f"_unnamedTask<{handle - 1}>")
        return handle, True

    def get_task_attribute_string(self, task, attribute):
        self._entry("get_task_attribute_string", task, attribute)
        if attribute == ATTR_TASK_NAME:
            return self._task(task).name
        raise NotModelled(f"task attribute {attribute:#x}")

    def create_ai_voltage_chan(self, task, physical_channel, name_to_assign_to_channel,
                               terminal_config, min_val, max_val, units, custom_scale_name):
        self._entry("create_ai_voltage_chan", task, physical_channel, name_to_assign_to_channel,
                    terminal_config, min_val, max_val, units, custom_scale_name)
        t = self._task(task)
        dev_name, _, chan = physical_channel.partition("/")
        dev = self._check_present(dev_name)
        if not chan.startswith("ai") or not chan[2:].isdigit() or int(chan[2:]) >= dev.n_ai:
            self._raise(ERR_NO_SUCH_CHANNEL)
        if max(abs(min_val), abs(max_val)) > max(dev.ranges) + 1e-12:
            self._raise(ERR_INVALID_VALUE)
        t.channels.append(FakeChannel(physical_channel, terminal_config, min_val, max_val,
                                      units))
        self._last_created = physical_channel

    def internal_get_last_created_chan(self):
        self._record("internal_get_last_created_chan", ())
        return self._last_created

    def cfg_samp_clk_timing(self, task, rate, source, active_edge, sample_mode, samps_per_chan):
        self._entry("cfg_samp_clk_timing", task, rate, source, active_edge, sample_mode,
                    samps_per_chan)
        t = self._task(task)
        dev = self._check_present(t.device)
        if not 0 < rate <= dev.max_rate:
            self._raise(ERR_INVALID_VALUE)
        t.rate = coerce_rate(float(rate), dev.timebase)
        if t.rate is None:
            self._raise(ERR_INVALID_VALUE)
        t.sample_mode, t.samps_per_chan = sample_mode, int(samps_per_chan)
        t.committed = False

    def get_timing_attribute_double(self, task, attribute):
        self._entry("get_timing_attribute_double", task, attribute)
        t = self._task(task)
        if attribute != ATTR_SAMP_CLK_RATE:
            raise NotModelled(f"timing attribute {attribute:#x}")
        if t.rate is None:
            self._raise(ERR_INVALID_VALUE)
        return t.rate

    def set_buffer_attribute_uint32(self, task, attribute, value):
        self._entry("set_buffer_attribute_uint32", task, attribute, value)
        if attribute != ATTR_BUF_INPUT_BUF_SIZE:
            raise NotModelled(f"buffer attribute {attribute:#x}")
        self._task(task).buffer_size = int(value)

    def get_buffer_attribute_uint32(self, task, attribute):
        self._entry("get_buffer_attribute_uint32", task, attribute)
        if attribute != ATTR_BUF_INPUT_BUF_SIZE:
            raise NotModelled(f"buffer attribute {attribute:#x}")
        return self._effective_buffer(self._task(task))

    def _effective_buffer(self, t: FakeTask) -> int:
        if t.buffer_size is not None:
            return t.buffer_size
        rate = t.rate or 0
        minimum = 1000 if rate <= 100 else 10_000 if rate <= 10_000 else 100_000
        return max(minimum, t.samps_per_chan or 0)

    def _reserve(self, t: FakeTask):
        dev = self._check_present(t.device)
        if dev.reserved_by not in (None, t.handle):
            self._raise(ERR_RESERVED)
        dev.reserved_by = t.handle

    def _release(self, t: FakeTask):
        dev = self.devices.get(t.device)
        if dev is not None and dev.reserved_by == t.handle:
            dev.reserved_by = None

    def task_control(self, task, action):
        self._entry("task_control", task, action)
        t = self._task(task)
        if action in (2, 3, 4):          # verify, commit, reserve
            if not t.channels:
                self._raise(-200478)     # no channels in task
            self._reserve(t)
            t.committed = action == 3 or t.committed
        elif action == 5:                # unreserve
            self._release(t)
        else:
            raise NotModelled(f"task_control action {action}")

    def start_task(self, task):
        self._entry("start_task", task)
        t = self._task(task)
        self._reserve(t)
        if t.rate is None:
            raise NotModelled("start of an untimed task")
        with self._cond:
            t.running = True
            t.t_start = self.now()
            t.read_pos = 0
            t.stalled_at = None

    def stop_task(self, task):
        self._entry("stop_task", task)
        t = self._task(task)
        with self._cond:
            t.running = False
            t.aborts += 1
            self._cond.notify_all()
        self._check_present(t.device)

    def clear_task(self, task):
        self._entry("clear_task", task)
        t = self.tasks.pop(task, None)
        if t is None:
            self._raise(-200088)
        with self._cond:
            t.running = False
            t.aborts += 1
            self._cond.notify_all()
        self._release(t)

    def get_read_attribute_uint32(self, task, attribute):
        self._entry("get_read_attribute_uint32", task, attribute)
        t = self._task(task)
        if attribute == ATTR_READ_NUM_CHANS:
            return len(t.channels)
        if attribute == ATTR_READ_AVAIL_SAMP_PER_CHAN:
            with self._cond:
                return max(0, min(self._produced(t), 1 << 31) - t.read_pos)
        raise NotModelled(f"read attribute {attribute:#x}")

    def read_analog_f64(self, task, num_samps_per_chan, timeout, fill_mode, read_array):
        self._entry("read_analog_f64", task, num_samps_per_chan, timeout, fill_mode, read_array)
        t = self._task(task)
        n = int(num_samps_per_chan)
        if fill_mode != GROUP_BY_CHANNEL or read_array.size < n * len(t.channels):
            raise NotModelled("read_analog_f64 with this fill mode / array size")
        deadline = self.now() + (timeout if timeout >= 0 else 1e9)
        with self._cond:
            aborts = t.aborts
            while True:
                dev = self.devices.get(t.device)
                if dev is None or not dev.present:
                    self._raise(ERR_DEVICE_GONE, 0)
                if t.aborts != aborts or not t.running:
                    self._raise(ERR_OPERATION_ABORTED, 0)
                produced = self._produced(t)
                buf = self._effective_buffer(t)
                if self.speed is not None and produced - t.read_pos > buf:
                    self._raise(ERR_SAMPLES_NO_LONGER_AVAILABLE, 0)
                # a scripted fault inside this read?
                fault = next(((k, c) for (k, c) in self._sample_faults
                              if t.read_pos <= k < t.read_pos + n), None)
                if fault is not None and produced >= fault[0]:
                    k, code = fault
                    self._sample_faults.remove(fault)
                    m = k - t.read_pos
                    read_array[:m] = self._samples(t, t.read_pos, m)
                    t.read_pos = k
                    self._raise(code, m)
                if produced - t.read_pos >= n:
                    read_array[:n] = self._samples(t, t.read_pos, n)
                    t.read_pos += n
                    self._cond.notify_all()
                    return read_array, n
                now = self.now()
                if now >= deadline:
                    m = max(0, produced - t.read_pos)
                    read_array[:m] = self._samples(t, t.read_pos, m)
                    t.read_pos += m
                    self._cond.notify_all()
                    self._raise(ERR_READ_TIMEOUT, m)
                wait = deadline - now
                if self.speed is not None and t.stalled_at is None:
                    due = t.t_start + (t.read_pos + n) / (self.speed * t.rate)
                    wait = min(wait, max(1e-4, due - now))
                if self._manual:
                    wait = 0.5              # woken by advance(); this is only a safety net
                self._waiting += 1
                self._cond.notify_all()
                try:
                    self._cond.wait(timeout=wait)
                finally:
                    self._waiting -= 1

    def _device_attr(self, name, device, attribute):
        self._entry(name, device, attribute)
        dev = self._check_present(device)
        table = {ATTR_DEV_PRODUCT_TYPE: dev.product_type, ATTR_DEV_SERIAL_NUM: dev.serial,
                 ATTR_DEV_AI_VOLTAGE_RNGS: list(dev.ranges),
                 ATTR_DEV_AI_MAX_SINGLE_CHAN_RATE: dev.max_rate,
                 ATTR_DEV_IS_SIMULATED: dev.simulated}
        if attribute not in table:
            raise NotModelled(f"device attribute {attribute:#x}")
        return table[attribute]

    def get_device_attribute_string(self, device_name, attribute):
        return self._device_attr("get_device_attribute_string", device_name, attribute)

    def get_device_attribute_uint32(self, device_name, attribute):
        return self._device_attr("get_device_attribute_uint32", device_name, attribute)

    def get_device_attribute_double(self, device_name, attribute):
        return self._device_attr("get_device_attribute_double", device_name, attribute)

    def get_device_attribute_double_array(self, device_name, attribute):
        return self._device_attr("get_device_attribute_double_array", device_name, attribute)

    def get_device_attribute_bool(self, device_name, attribute):
        return self._device_attr("get_device_attribute_bool", device_name, attribute)


@contextlib.contextmanager
def no_runtime():
    """nidaqmx as on a machine without the NI-DAQmx C runtime: creating any interpreter raises
    the real ``DaqNotFoundError`` (with nidaqmx's own message)."""
    from nidaqmx._lib import _DAQ_NOT_FOUND_MESSAGE

    def select(grpc_options=None, interpreter=None):
        raise DaqNotFoundError(_DAQ_NOT_FOUND_MESSAGE)
    with mock.patch.object(nidaqmx.utils, "_select_interpreter", side_effect=select):
        yield
