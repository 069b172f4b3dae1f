"""Simulated load cell + amplifier + NI USB-6211 (hardware-timed, buffered).

Chain per sample k (time t0 + k/rate on the rig clock, t0 one sample period after start):
    F = packing force at the stage's true position        (N)
        + the load placed on the cell (``place_load``: simulated calibration masses)
    V = F / true_sensitivity + zero_offset                 (V, amplifier output)
    first-order low-pass (time constant ``filter_tau``)    (exact discrete form)
    + Gaussian noise (``noise`` V rms)
    16-bit quantisation of ±v_range, clipped to the range
A host buffer of ``buffer_size`` samples overflows, like DAQmx, when nobody reads in time: the
next read raises BufferOverflow and the task stops.

The load-cell settings mean what they mean for the real driver (:mod:`drivers.load_cell`): the
N/V the sensor *uses* comes from the nominal sensitivity or the calibration file. The cell's
*true* sensitivity (``true_sensitivity``, N/V, or ``true_sensitivity_error`` relative to the
nominal one) is what the simulated physics uses. It equals the nominal one unless set, so that
runs on the built-in simulated rigs reproduce the model exactly; ``softrig calibrate force
--simulate-masses`` sets it off by a few per cent (as a real cell differs from its data sheet)
so that the calibration has something to find.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from core import settings as kinds
from core.settings import Setting
from drivers.clock import Clock
from drivers.errors import BufferOverflow, DeviceTimeout, LimitExceeded, NotReady
from drivers.interfaces import DeviceInfo, ForceSensor, SampleBlock
from drivers.load_cell import LOAD_CELL_SETTINGS, LoadCellCalibration
from drivers.rig import RigContext
from drivers.settings import finite

from .device import ReadingFaults, SimSampler
from .faults import FAULT_PLAN, arm_plan
from .packing import PlateForce, Truth, plate_packing, shared_truth

RANGES = (0.2, 1.0, 5.0, 10.0)


class SimForceSensor(SimSampler, LoadCellCalibration, ForceSensor):
    """See module docstring. ``truth`` supplies ``packing.force`` and ``stage.true_positions``.

    Args (SI): the load-cell settings of :mod:`drivers.load_cell` (``calibration`` or
    ``sensitivity`` + ``sensitivity_unit`` (+ ``excitation``, ``amplifier_gain``),
    ``capacity``, ``calibration_file``, ``calibration_max_age``), ``terminal_config``
    (recorded only), true_sensitivity (N/V, default nominal × (1 + true_sensitivity_error),
    true_sensitivity_error default 0),
    zero_offset (V, the unloaded amplifier output the tare should find), filter_tau (s),
    noise (V rms), rate (S/s), block_size, v_range (V), buffer_size (samples).
    """

    def __init__(self, name: str, clock: Clock, truth: Truth, *, seed: int = 0,
                 calibration: float | None = None, capacity: float | None = None,
                 sensitivity: float | None = None, sensitivity_unit: str | None = None,
                 excitation: float | None = None, amplifier_gain: float | None = None,
                 calibration_file: str | None = None, calibration_max_age: float | None = None,
                 terminal_config: str = "DIFF", true_sensitivity: float | None = None,
                 true_sensitivity_error: float = 0.0,
                 zero_offset: float = 0.012,
                 filter_tau: float = 1.0e-3, noise: float = 2e-4, rate: float = 1000.0,
                 block_size: int = 100, v_range: float = 10.0, buffer_size: int | None = None,
                 offset: float = 0.0):
        self._init_sim(name, clock)
        self.truth = truth
        self._plate: PlateForce | None = None    # truth.packing, once checked plate-compressed
        self._rng = np.random.default_rng([seed, 2])
        if calibration is None and sensitivity is None and calibration_file is None:
            calibration = 2.0
        cal = self._setup_load_cell(
            name, capacity=capacity, sensitivity=sensitivity, sensitivity_unit=sensitivity_unit,
            excitation=excitation, amplifier_gain=amplifier_gain, calibration=calibration,
            calibration_file=calibration_file, calibration_max_age=calibration_max_age)
        nominal = self._load_cell.nominal if self._load_cell.nominal is not None else cal
        if true_sensitivity is None:
            true_sensitivity = nominal * (1.0 + finite(true_sensitivity_error,
                                                       "true_sensitivity_error", name))
        self._true_cal = finite(true_sensitivity, "true_sensitivity", name)
        if self._true_cal == 0:
            raise ValueError(f"{name}: true_sensitivity must be non-zero")
        self._terminal_config = str(terminal_config)
        self._load = 0.0
        self._zero = float(zero_offset)
        self._filter_tau = float(filter_tau)
        self._noise = float(noise)
        self._buffer_size = buffer_size
        self._filter_state: float | None = None
        self._reading_faults = ReadingFaults()
        self._cal = float(cal)
        self._off = float(offset)
        self.configure(rate=rate, block_size=block_size, v_range=v_range,
                       calibration=cal, offset=offset)

    # -- configuration
    def configure(self, *, rate: float, block_size: int, v_range: float = 10.0,
                  calibration: float | None = None, offset: float | None = None) -> None:
        if self._running:
            raise NotReady("configure while acquiring", device=self.name)
        if not (isinstance(rate, (int, float)) and math.isfinite(rate) and 0 < rate <= 250e3):
            raise LimitExceeded(f"rate {rate!r} S/s outside (0, 250000]", device=self.name)
        if not (isinstance(block_size, int) and block_size >= 1):
            raise ValueError(f"{self.name}: block_size must be an int >= 1, got {block_size!r}")
        if v_range not in RANGES:
            raise LimitExceeded(f"input range ±{v_range} V not one of {RANGES}", device=self.name)
        if calibration is not None:
            if not (math.isfinite(calibration) and calibration != 0):
                raise ValueError(f"{self.name}: calibration must be finite and non-zero")
            self._cal = float(calibration)
        if offset is not None:
            if not math.isfinite(offset):
                raise ValueError(f"{self.name}: offset must be finite")
            self._off = float(offset)
        self._rate = float(rate)
        self._block = int(block_size)
        self._range = float(v_range)
        self._buffer = int(self._buffer_size or max(10 * self._block, int(10 * self._rate)))
        self._sample_index = np.arange(self._block)   # k − first k of a block, shape (block,)
        self._alpha = -math.expm1(-1.0 / (self._rate * self._filter_tau))  # low-pass gain
        self._lsb = 2 * self._range / 65536           # V per ADC code

    @property
    def rate(self) -> float:
        return self._rate

    @property
    def requested_rate(self) -> float:
        """The rate asked for, S/s (the simulated DAQ runs it exactly)."""
        return self._rate

    @property
    def block_size(self) -> int:
        return self._block

    @property
    def v_range(self) -> float:
        return self._range

    @property
    def calibration(self) -> float:
        return self._cal

    @property
    def offset(self) -> float:
        return self._off

    @property
    def noise_sd(self) -> float:
        """The readings' noise σ in N: the white noise plus the ADC's quantisation (one code
        is uniform over ±½ LSB), through the configured calibration."""
        return abs(self._cal) * math.sqrt(self._noise ** 2 + self._lsb ** 2 / 12.0)

    @property
    def true_sensitivity(self) -> float:
        """The simulated cell's true sensitivity, N/V (what a calibration should find)."""
        return self._true_cal

    def place_load(self, force: float) -> None:
        """Simulation only: a known load (N, compression positive) now rests on the cell, e.g.
        calibration masses × g; 0 removes it. Takes effect from the next sample on."""
        self._load = finite(force, "placed load (N)", self.name)

    # -- Device
    def connect(self) -> DeviceInfo:
        info = self._connect(DeviceInfo(name=self.name, model="simulated NI USB-6211 + Futek "
                                        "LSB210", serial="SIM",
                                        extra={"range": self._range, "rate": self._rate,
                                               "terminal_config": self._terminal_config}))
        self._report_calibration("SIM")
        return info

    # -- acquisition (start/stop/close: SimSampler)
    def read(self, timeout: float = 10.0, blocks: int = 1) -> SampleBlock:
        self._require_running("read")
        n = self._block * int(blocks)
        t_end = self._t0 + (self._k + n - 1) / self._rate
        wait = t_end - self.clock.now()
        if wait > timeout:
            raise DeviceTimeout(f"block needs {wait:.3g} s > timeout", device=self.name)
        self.clock.sleep_until(t_end)
        self.faults.check("read")
        available = int(math.floor((self.clock.now() - self._t0) * self._rate + 1e-9)) + 1 - self._k
        if available > self._buffer:
            self._running = False
            raise BufferOverflow(f"{available} samples waiting > buffer of {self._buffer}: "
                                 "samples lost, acquisition stopped", device=self.name,
                                 code=-200279, samples_kept=0)
        k = self._k + (self._sample_index if n == self._block else np.arange(n))
        t = self._t0 + k / self._rate
        self._k += n
        volts = self._reading_faults.apply(self.faults, t, self._volts(t),
                                           self._range - self._lsb)
        return SampleBlock(t=t, values=self._cal * (volts - self._off), raw=volts)

    def _volts(self, t: np.ndarray) -> np.ndarray:
        """The ADC's readings (V) at sample times ``t`` (s, shape (n,)), in order."""
        truth = self.truth
        if truth.stage is not None:
            if self._plate is None:      # checked once: the check is a typing.Protocol's
                self._plate = plate_packing(truth.packing, self.name)
            force = self._plate.force(t, truth.stage.true_positions(t))
        else:
            force = np.zeros_like(t)
        v = (force + self._load) / self._true_cal + self._zero
        y0 = float(v[0]) if self._filter_state is None else self._filter_state
        y = _lowpass(v, self._alpha, y0)
        self._filter_state = float(y[-1])
        y += self._noise * self._rng.standard_normal(y.shape[0])
        lsb = self._lsb
        codes = np.rint(y / lsb, out=y)   # np.round to 0 decimals, without its wrapper
        # the ADC's range: minimum/maximum, not np.clip (whose wrapper costs more than a
        # one-sample block's whole arithmetic)
        np.maximum(codes * lsb, -self._range, out=y)
        return np.minimum(y, self._range - lsb, out=y)


#: Blocks up to this length are filtered by a plain loop, longer ones by a vectorised scan.
_LOOP_FILTER_MAX = 32


def _lowpass(x: np.ndarray, alpha: float, y0: float) -> np.ndarray:
    """y_k = y_{k−1} + alpha (x_k − y_{k−1}), y_{−1} = y0 (exact first-order hold-free form).

    ``x``: shape (n,), volts; returns shape (n,). Long blocks use a doubling scan of the
    linear recursion y_k = β y_{k−1} + α x_k (β = 1 − α): after the pass with shift s every
    y_k holds the terms β^i α x_{k−i} for i < 2s, so log2(n) numpy passes give the whole
    sum; it stops once β^s is below round-off. (scipy.signal's lfilter would do the same
    but its import costs about 1.5 s in every process that simulates a load cell.)
    """
    if x.shape[0] <= _LOOP_FILTER_MAX:
        y = np.empty(x.shape[0])
        prev = y0
        for k, xk in enumerate(x.tolist()):
            prev += alpha * (xk - prev)
            y[k] = prev
        return y
    beta = 1.0 - alpha
    y = alpha * x
    y[0] += beta * y0
    shift, weight = 1, beta
    while shift < y.shape[0] and weight > 1e-18:
        y[shift:] = y[shift:] + weight * y[:-shift]
        shift, weight = 2 * shift, weight * weight
    return y


#: rig-file settings of the ``sim`` force sensor
SETTINGS: dict[str, Setting] = {
    "faults": FAULT_PLAN,
    **LOAD_CELL_SETTINGS,
    "zero_offset": Setting(kinds.quantity("voltage"), "simulated amplifier zero, V"),
    "filter_tau": Setting(kinds.non_negative("time"), "simulated low-pass time constant, s"),
    "noise": Setting(kinds.non_negative("voltage"), "simulated voltage noise (σ), V"),
    "terminal_config": Setting(kinds.choice("DIFF", "RSE", "NRSE", "PSEUDO_DIFF"),
                               "recorded only (the simulated DAQ channel)"),
    "true_sensitivity": Setting(kinds.quantity("sensitivity", lo=0.0, lo_open=True),
                                "simulated cell's true sensitivity, N/V"),
    "true_sensitivity_error": Setting(kinds.quantity("number"), "simulated cell's true "
                                      "sensitivity relative to the nominal one, minus 1"),
}


def build(name: str, settings: dict[str, Any], ctx: RigContext) -> SimForceSensor:
    settings = dict(settings)
    plan = settings.pop("faults", ())
    truth = shared_truth(ctx)
    if "stage" in ctx.settings.devices:
        plate_packing(truth.packing, name)   # a stage presses on a plate-compressed one
    cell = SimForceSensor(name, ctx.clock, truth, seed=ctx.seed, **settings)
    arm_plan(cell.faults, plan)
    return cell
