"""Device contracts of softrig. SI units everywhere: m, m/s, s, N, V, Pa.

One contract layer: the abstract base classes :class:`Stage`, :class:`ForceSensor`,
:class:`PressureController` and :class:`StrainSensor`. Every back-end (real or simulated)
subclasses one of them, and code that uses a device (the run engine, the GUI's device jobs)
types against them. They also hold the code back-ends share: the uniform safe-state operation
``make_safe``, the setpoint check ``check_value``, the limit validation of ``set_limits``,
``wait_until_still``, ``tare``, and what the safety monitor reads — each sensor's
``measurable_range`` (a limit beyond it could never trip), the load cell's clipped samples
(:meth:`ForceSensor.clipped`) and the stage controller's :meth:`Stage.health`.

The safe-state contract: ``make_safe(clock, immediate=..., retract_to=...)`` makes one attempt
to bring the device to its safe state (stage stopped and, unless ``immediate``, moved to
``retract_to``; pressure vented; acquisition stopped), **never raises**, and returns a
:class:`SafeOutcome` saying what was done, whether a read-back confirmed the safe state, and
what was read back. Whoever calls it retries it within a time budget.

Sign conventions (one place, used everywhere):
- ``Stage`` position is the plate's coordinate in metres and **increases as the plate moves
  down into the packing**. A back-end whose controller counts the other way maps the sign
  itself (setting ``axis_sign``). The compression displacement used by the models is
  ``u = position - contact_position`` (positive = compressed, <= 0 = no contact).
- ``ForceSensor`` forces are **positive in compression** (the packing pushing on the plate).
- ``PressureController`` pressures are gauge pressures in Pa, positive = compressing.
- ``StrainSensor`` strains are dimensionless, positive in compression.

Every failure is an exception from :mod:`drivers.errors`.
"""
from __future__ import annotations

import abc
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .clock import Clock
from .errors import ConnectionLost, DeviceError, DeviceTimeout, LimitExceeded, NotReady, ReplyError

#: a read-back value in a SafeOutcome: a position (m), a pressure (Pa), a flag, or None when
#: it could not be read
Readback = float | bool | None


@dataclass(frozen=True)
class DeviceInfo:
    """What a device says about itself after ``connect``: name, model, serial, firmware, extra."""

    name: str
    model: str = ""
    serial: str = ""
    firmware: str = ""
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class SampleBlock:
    """A block of hardware-timed samples.

    Attributes:
        t: sample times in s on the rig clock, shape (n,), strictly increasing.
        values: calibrated values (N for force, dimensionless for strain), shape (n,).
        raw: the raw signal the values come from (V for a load cell; for a strain sensor the
            same as ``values``), shape (n,).
    """

    t: np.ndarray
    values: np.ndarray
    raw: np.ndarray

    def __len__(self) -> int:
        return int(self.t.shape[0])


@dataclass(frozen=True)
class StageHealth:
    """What a stage controller reports about itself while it works (:meth:`Stage.health`).

    Attributes:
        servo_on: the closed loop is on (False after a motion error switched it off).
        fault: the *first* fault since the last move, reference or recovery (a motion error,
            a limit switch, ...), with the controller's code and text; None when there is
            none. A later error never replaces it.
        negative_limit, positive_limit: the stage sits on a limit switch.
    """

    servo_on: bool
    fault: DeviceError | None = None
    negative_limit: bool = False
    positive_limit: bool = False

    def problem(self) -> str | None:
        """Why the stage cannot go on moving under control (None when it can)."""
        if self.fault is not None:
            return f"controller fault {type(self.fault).__name__}: {self.fault}"
        if not self.servo_on:
            return "the servo (closed loop) is off"
        if self.negative_limit or self.positive_limit:
            side = "negative" if self.negative_limit else "positive"
            return f"the stage is on its {side} limit switch"
        return None


@dataclass(frozen=True)
class SafeOutcome:
    """The result of one or more ``make_safe`` attempts on one device.

    Attributes:
        device: the device's name.
        actions: what was commanded, in order ("reconnect", "stop", "recover", "retract to
            … m", "vent", ...), whether or not it got to its end.
        confirmed: the actions a read-back showed done (a retract cut short by an immediate
            stop is commanded, not confirmed).
        completed: True only when a read-back after the actions showed the safe state.
        readback: what was read back afterwards, e.g. ``{"position": m, "moving": False,
            "retracted": True}`` for a stage, ``{"setpoint": 0.0, "pressure": Pa}`` for a
            pressure controller; a value that could not be read is None.
        error: the last failure ("" when none).
        attempts: how many attempts were made (the caller's retries).
    """

    device: str
    actions: tuple[str, ...]
    completed: bool
    readback: dict[str, Readback]
    error: str = ""
    attempts: int = 1
    confirmed: tuple[str, ...] = ()

    def after(self, earlier: SafeOutcome) -> SafeOutcome:
        """This outcome as the last of a series of attempts whose previous one is ``earlier``:
        actions accumulate, the read-back, confirmation and completion are this attempt's."""
        return SafeOutcome(self.device, earlier.actions + self.actions, self.completed,
                           self.readback, self.error, earlier.attempts + self.attempts,
                           self.confirmed)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form (the run metadata's ``safe_state`` entries)."""
        return {"device": self.device, "actions": list(self.actions),
                "confirmed": list(self.confirmed), "completed": self.completed,
                "readback": dict(self.readback), "error": self.error,
                "attempts": self.attempts}


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


# ---------------------------------------------------------------------- shared limit checks
def check_within(value: float, low: float, high: float, what: str, unit: str,
                 device: str = "", code: tuple[int, str] | None = None) -> float:
    """``value`` as a float if finite and in [low, high]; else LimitExceeded naming ``what``,
    the value and the allowed interval (in ``unit``), with the vendor ``code`` (number, text)
    a controller would answer, if given."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise limit_error(f"{what} must be a number, got {value!r}", device, code) from None
    if not (math.isfinite(x) and low <= x <= high):
        raise limit_error(f"{what} {value!r} {unit} outside [{low:g}, {high:g}] {unit}",
                          device, code)
    return x


def limit_error(message: str, device: str = "",
                code: tuple[int, str] | None = None) -> LimitExceeded:
    """A LimitExceeded for ``device``, with the vendor (code, text) when there is one."""
    if code is None:
        return LimitExceeded(message, device=device)
    return LimitExceeded(message, device=device, code=code[0], vendor_text=code[1])


def check_limit_pair(low: float, high: float, allowed: tuple[float, float], what: str,
                     unit: str, device: str = "") -> tuple[float, float]:
    """A pair of software limits (low < high, both finite, inside ``allowed`` up to a relative
    1e-9 of its span, clamped into it). ValueError naming the device, ``what`` and the values."""
    prefix = f"{device}: " if device else ""
    try:
        lo_v, hi_v = float(low), float(high)
    except (TypeError, ValueError):
        raise ValueError(f"{prefix}{what} must be numbers, got ({low!r}, {high!r})") from None
    if not (math.isfinite(lo_v) and math.isfinite(hi_v)):
        raise ValueError(f"{prefix}{what} must be finite, got ({low!r}, {high!r}) {unit}")
    if not lo_v < hi_v:
        raise ValueError(f"{prefix}{what} need low < high, got ({lo_v:g}, {hi_v:g}) {unit}")
    a, b = allowed
    eps = 1e-9 * (b - a)
    if lo_v < a - eps or hi_v > b + eps:
        raise ValueError(f"{prefix}{what} ({lo_v:g}, {hi_v:g}) {unit} outside the allowed "
                         f"range ({a:g}, {b:g}) {unit}")
    return max(lo_v, a), min(hi_v, b)


def check_reading_rate(rate: Any, refresh_period: float, device: str = "") -> float:
    """``rate`` (readings/s) as a float if positive, finite and at most ``1 / refresh_period``
    (the controller's data refresh, s): reading faster returns the same reading again, which
    averaging would count as independent. ValueError naming the device, the rate, the
    refresh and the highest rate allowed."""
    prefix = f"{device}: " if device else ""
    try:
        x = float(rate)
    except (TypeError, ValueError):
        raise ValueError(f"{prefix}rate must be a number of readings/s, got {rate!r}") from None
    if not (math.isfinite(x) and x > 0):
        raise ValueError(f"{prefix}rate must be a positive number of readings/s, got {rate!r}")
    top = 1.0 / refresh_period
    if x > top * (1 + 1e-9):
        raise ValueError(f"{prefix}rate {x:g} readings/s is above what the controller delivers: "
                         f"it refreshes its data every {refresh_period * 1e3:g} ms, so at most "
                         f"{top:g} readings/s (faster reads return the same reading again)")
    return x


# ---------------------------------------------------------------------- shared code (ABCs)
class Device(abc.ABC):
    """Common life cycle of the back-ends: ``connect`` → use → ``close``; a context manager."""

    name: str

    @abc.abstractmethod
    def connect(self) -> DeviceInfo:
        """Open the device and read its identity. Raises ConnectionLost / DeviceNotAvailable."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the device; always safe to call, also after a fault or twice."""

    @property
    @abc.abstractmethod
    def connected(self) -> bool:
        """True between a successful ``connect`` and ``close``."""

    @abc.abstractmethod
    def make_safe(self, clock: Clock, *, immediate: bool = False,
                  retract_to: float | None = None) -> SafeOutcome:
        """One attempt to bring the device to its safe state (stage stopped and, unless
        ``immediate``, moved to ``retract_to``; pressure vented; acquisition stopped). Never
        raises: the outcome says what was done, what a read-back confirmed and what failed.
        Whoever calls it retries it within a time budget."""

    def __enter__(self) -> Device:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _reconnect_if_needed(self, actions: list[str]) -> None:
        if not self.connected:
            self.connect()
            actions.append("reconnect")

    def _with_reconnect(self, actions: list[str], step: Callable[[], None]) -> None:
        """``step()`` on a connected device; once more after a close and reconnect if the
        link turns out to be lost (ConnectionLost)."""
        self._reconnect_if_needed(actions)
        try:
            step()
        except ConnectionLost:
            self.close()
            self.connect()
            actions.append("reconnect")
            step()


class Stage(Device):
    """A closed-loop linear stage (the C-863 + M-451 moving the compression plate)."""

    #: |read-back − retract target| in m below which a retract counts as done
    retract_tolerance: float = 5e-6
    #: the controller's (code, text) for a refused target / velocity, if it has them
    target_error: tuple[int, str] | None = None
    velocity_error: tuple[int, str] | None = None

    @abc.abstractmethod
    def reference(self, timeout: float = 60.0) -> None:
        """Home the axis (reference move) and wait until referenced. Raises DeviceTimeout."""

    @property
    @abc.abstractmethod
    def referenced(self) -> bool:
        """True once the axis knows its absolute position."""

    @property
    @abc.abstractmethod
    def travel_limits(self) -> tuple[float, float]:
        """Soft travel limits (min, max) in m, as read from the device."""

    @property
    @abc.abstractmethod
    def max_velocity(self) -> float:
        """Largest allowed velocity in m/s, as read from the device."""

    @abc.abstractmethod
    def set_velocity(self, v: float) -> None:
        """Velocity for the next moves in m/s, 0 < v <= max_velocity, else LimitExceeded."""

    @abc.abstractmethod
    def move_to(self, position: float) -> None:
        """Start an absolute move (non-blocking). Outside travel limits → LimitExceeded;
        unreferenced → NotReady."""

    @abc.abstractmethod
    def position(self) -> float:
        """Measured position in m."""

    @abc.abstractmethod
    def is_moving(self) -> bool:
        """True while the axis is in motion."""

    @abc.abstractmethod
    def health(self) -> StageHealth:
        """The controller's own state now: servo, the first fault since the last move (a
        motion error, a limit switch, ...) and the limit switches. Cheap enough to call
        several times a second while the stage moves; reading it never clears a fault for
        the caller (the first fault stays reported until a move, reference or recovery).
        Raises ConnectionLost / DeviceTimeout / ReplyError when the controller cannot be
        asked."""

    @property
    def acceleration(self) -> float | None:
        """Acceleration and deceleration of moves in m/s² when known (None otherwise): the
        lag a move's start and end may show against a constant-velocity path."""
        return None

    @abc.abstractmethod
    def stop(self) -> None:
        """Immediate stop (no deceleration ramp). Never raises for 'stopped' status codes."""

    @abc.abstractmethod
    def halt(self) -> None:
        """Smooth stop with the configured deceleration."""

    def recover(self) -> None:
        """Bring the controller back from a fault to a state that can move (clear errors,
        servo on), as its manual documents. Back-ends that can do this override it; this
        default raises NotReady naming the back-end."""
        raise NotReady(f"{type(self).__name__} has no documented recovery from a fault",
                       device=self.name)

    def check_value(self, value: float) -> None:
        """LimitExceeded unless ``value`` (m) is a finite position inside ``travel_limits``."""
        lo, hi = self.travel_limits
        check_within(value, lo, hi, "target", "m", self.name, self.target_error)

    def check_velocity(self, v: float) -> float:
        """``v`` (m/s) as a float if finite and 0 < v <= ``max_velocity``, else LimitExceeded."""
        x = check_within(v, 0.0, self.max_velocity, "velocity", "m/s", self.name,
                         self.velocity_error)
        if x <= 0.0:
            raise limit_error(f"velocity {v!r} m/s must be > 0", self.name, self.velocity_error)
        return x

    def wait_until_still(self, clock: Clock, timeout: float = 60.0, poll: float = 0.01) -> None:
        """Poll ``is_moving`` on ``clock`` until the move ends; DeviceTimeout after
        ``timeout`` s."""
        deadline = clock.now() + timeout
        while self.is_moving():
            if clock.now() > deadline:
                raise DeviceTimeout(f"move did not finish within {timeout} s", device=self.name)
            clock.sleep(poll)

    def make_safe(self, clock: Clock, *, immediate: bool = False,
                  retract_to: float | None = None, timeout: float = 120.0) -> SafeOutcome:
        """Stop at once (halt if the stop is refused); unless ``immediate``, retract to
        ``retract_to`` at half the maximum velocity, recovering the controller once if the
        retract is refused (motion error, servo off). Then read back position and motion.
        Completed when the stage reads back still and, for a retract, within
        ``retract_tolerance`` of the target. Never raises."""
        actions: list[str] = []
        error = ""
        def stop() -> None:
            try:
                self.stop()
                actions.append("stop")
            except ConnectionLost:
                raise
            except Exception:  # noqa: BLE001 - a refused stop: the ramped halt may still work
                self.halt()
                actions.append("halt")

        retract = "" if retract_to is None else f"retract to {retract_to:.6g} m"
        try:
            self._with_reconnect(actions, stop)
            if not immediate and retract_to is not None:
                if not self.referenced:
                    raise NotReady("axis not referenced: its position is unknown, no retract",
                                   device=self.name)
                actions.append(retract)
                try:
                    self._retract(clock, retract_to, timeout)
                except ConnectionLost:
                    raise
                except Exception:  # noqa: BLE001 - e.g. servo off after a motion error
                    self.recover()
                    actions += ["recover", retract]
                    self._retract(clock, retract_to, timeout)
        except Exception as exc:  # noqa: BLE001 - the outcome says what failed
            error = _describe(exc)
        readback = self._stage_readback(retract_to)
        still = readback["moving"] is False
        retracted = readback["retracted"] is True
        confirmed = tuple(a for a in dict.fromkeys(actions)
                          if (a in ("stop", "halt") and still)
                          or (a == retract and still and retracted)
                          or a in ("reconnect", "recover"))
        done = still and (retract_to is None or immediate or retracted)
        return SafeOutcome(self.name, tuple(actions), bool(done and not error), readback, error,
                           confirmed=confirmed)

    def _retract(self, clock: Clock, target: float, timeout: float) -> None:
        self.set_velocity(min(self.max_velocity, self.max_velocity * 0.5))
        self.move_to(target)
        self.wait_until_still(clock, timeout=timeout, poll=0.05)

    def _stage_readback(self, target: float | None) -> dict[str, Readback]:
        out: dict[str, Readback] = {"position": None, "moving": None, "retracted": None}
        try:
            pos = self.position()
            out["position"] = pos
            if target is not None:
                out["retracted"] = abs(pos - target) <= self.retract_tolerance
        except Exception:  # noqa: BLE001 - unreadable: reported as None
            pass
        try:
            out["moving"] = bool(self.is_moving())
        except Exception:  # noqa: BLE001
            pass
        return out


class _Acquisition(Device):
    """What streaming sensors share: their safe state is "acquisition stopped"."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop acquisition (safe to call when stopped)."""

    def make_safe(self, clock: Clock, *, immediate: bool = False,
                  retract_to: float | None = None) -> SafeOutcome:
        """Stop acquisition (nothing to do when not connected). Never raises."""
        if not self.connected:
            return SafeOutcome(self.name, ("none (not connected)",), True, {})
        try:
            self.stop()
        except Exception as exc:  # noqa: BLE001
            return SafeOutcome(self.name, ("stop acquisition",), False, {}, _describe(exc))
        return SafeOutcome(self.name, ("stop acquisition",), True, {},
                           confirmed=("stop acquisition",))


class ForceSensor(_Acquisition):
    """A load cell read through an amplifier and a DAQ: hardware-timed blocks of forces."""

    @abc.abstractmethod
    def configure(self, *, rate: float, block_size: int, v_range: float = 10.0,
                  calibration: float | None = None, offset: float | None = None) -> None:
        """Set sample rate (S/s), samples per block, input range ±``v_range`` V, calibration
        (N/V) and tare offset (V). Bad values → ValueError / LimitExceeded. Only while stopped."""

    @property
    @abc.abstractmethod
    def rate(self) -> float:
        """Sample rate in S/s."""

    @property
    @abc.abstractmethod
    def calibration(self) -> float:
        """Calibration in N/V: force = calibration · (V − offset)."""

    @property
    @abc.abstractmethod
    def offset(self) -> float:
        """Tare offset in V."""

    #: fraction of the input range at and beyond which a sample counts as clipped
    CLIP_FRACTION = 0.999

    @property
    def capacity(self) -> float | None:
        """Rated capacity of the load cell in N, when known."""
        return None

    def clip_level(self) -> float:
        """|raw| in V at and beyond which the input clips (``CLIP_FRACTION`` of the range)."""
        return self.CLIP_FRACTION * self.v_range

    def clipped(self, block: SampleBlock) -> np.ndarray:
        """Which samples of ``block`` are clipped by the input range (bool, shape (n,)): the
        force may have been anything beyond them."""
        return np.abs(block.raw) >= self.clip_level()

    @property
    def input_range(self) -> tuple[float, float]:
        """(low, high) force in N the input reads before it clips: ± the clip level times the
        calibration, from the tare offset (it moves with the offset)."""
        clip = self.clip_level()
        low, high = sorted((self.calibration * (-clip - self.offset),
                            self.calibration * (clip - self.offset)))
        return float(low), float(high)

    @property
    def measurable_range(self) -> tuple[float, float]:
        """(low, high) force in N this sensor can measure now: the :attr:`input_range`, and
        at most ± the rated capacity."""
        low, high = self.input_range
        cap = self.capacity
        if cap is not None:
            low, high = max(low, -cap), min(high, cap)
        return low, high

    @abc.abstractmethod
    def start(self) -> None:
        """Start continuous acquisition; sample k has time t0 + k/rate on the rig clock."""

    @abc.abstractmethod
    def read(self, timeout: float = 10.0, blocks: int = 1) -> SampleBlock:
        """The next ``blocks`` blocks of ``block_size`` samples as one, waiting (on the rig
        clock) until they are complete (a reader that checks the data as they come reads one
        block at a time, and more at once when it may wait longer). What comes right before
        a failure may be shorter (the data read before it). Raises BufferOverflow (samples
        lost; data before the loss was delivered), DeviceTimeout, ConnectionLost."""

    def tare(self, duration: float = 1.0) -> float:
        """Average the unloaded signal for ``duration`` s and store it as the offset (V).

        The sensor must be stopped; it is started and stopped again. Returns the offset in V.
        Raises ReplyError when a reading is NaN or infinite and LimitExceeded when one is at
        the input range's end (the offset would be wrong); the old offset stays.
        """
        self.start()
        try:
            volts = []
            need = max(1, int(round(duration * self.rate)))
            got = 0
            while got < need:
                block = self.read()
                volts.append(block.raw)
                got += len(block)
        finally:
            self.stop()
        samples = np.concatenate(volts)[:need]
        if not np.all(np.isfinite(samples)):
            raise ReplyError(f"tare: {int(np.count_nonzero(~np.isfinite(samples)))} of "
                             f"{need} unloaded readings are NaN or infinite: the sensor or "
                             f"its wiring is faulty", device=self.name)
        clipped = int(np.count_nonzero(np.abs(samples) >= self.clip_level()))
        if clipped:
            raise LimitExceeded(f"tare: {clipped} of {need} unloaded readings are at the end "
                                f"of the ±{self.v_range:g} V input range: the cell is loaded "
                                f"beyond what it can measure, or its wiring is faulty; unload "
                                f"it (or choose a larger v_range) and tare again",
                                device=self.name)
        offset = float(np.mean(samples))
        self.configure(rate=self.rate, block_size=self.block_size, v_range=self.v_range,
                       calibration=self.calibration, offset=offset)
        self.tare_samples = samples
        return offset

    #: the raw unloaded readings (V) of the last :meth:`tare` (their noise tells a frozen
    #: reading from a live one: the run engine's check of frozen readings uses them)
    tare_samples: np.ndarray | None = None

    @property
    @abc.abstractmethod
    def block_size(self) -> int:
        """Samples per block."""

    @property
    @abc.abstractmethod
    def v_range(self) -> float:
        """Input range ±V."""


class PressureController(Device):
    """A pressure controller channel (Fluigent LineUP Flow EZ)."""

    #: how long (s, rig clock) ``make_safe`` waits for the pressure to come down
    vent_wait: float = 10.0

    @property
    @abc.abstractmethod
    def pressure_range(self) -> tuple[float, float]:
        """(min, max) pressure in Pa the channel can produce."""

    @property
    @abc.abstractmethod
    def limits(self) -> tuple[float, float]:
        """Software limits (low, high) in Pa, inside ``pressure_range``."""

    @abc.abstractmethod
    def set_limits(self, low: float, high: float) -> None:
        """Set the software limits in Pa (ValueError if outside the range or low >= high);
        back-ends validate with :meth:`checked_limits`."""

    @abc.abstractmethod
    def set_pressure(self, p: float) -> None:
        """New setpoint in Pa; outside ``limits`` → LimitExceeded, nothing is sent."""

    @abc.abstractmethod
    def pressure(self) -> tuple[float, float]:
        """(time on the rig clock in s, measured pressure in Pa)."""

    @property
    @abc.abstractmethod
    def setpoint(self) -> float:
        """Last accepted setpoint in Pa."""

    @property
    @abc.abstractmethod
    def rate(self) -> float:
        """Pressure readings per second the run engine takes (S/s): the controller's refresh
        rate unless the setting ``rate`` asks for fewer (never more, see
        :func:`check_reading_rate`)."""

    @property
    def measurable_range(self) -> tuple[float, float]:
        """(low, high) pressure in Pa the channel can measure: its range."""
        return self.pressure_range

    def checked_limits(self, low: float, high: float) -> tuple[float, float]:
        """The validated (low, high) software limits in Pa for :meth:`set_limits`."""
        return check_limit_pair(low, high, self.pressure_range, "pressure limits", "Pa",
                                self.name)

    def check_value(self, value: float) -> None:
        """LimitExceeded unless ``value`` (Pa) is a finite setpoint inside ``limits``."""
        lo, hi = self.limits
        check_within(value, lo, hi, "setpoint", "Pa", self.name)

    def vent(self) -> None:
        """Safe state: setpoint 0 Pa. Always allowed, whatever the software limits."""
        self.set_pressure(0.0)

    def vent_tolerance_pa(self) -> float:
        """|p| in Pa below which the channel counts as vented: 1 % of the range span."""
        lo, hi = self.pressure_range
        return 0.01 * (hi - lo)

    def make_safe(self, clock: Clock, *, immediate: bool = False,
                  retract_to: float | None = None) -> SafeOutcome:
        """Vent (setpoint 0 Pa); unless ``immediate``, wait up to ``vent_wait`` s on ``clock``
        until the read-back is within :meth:`vent_tolerance_pa` of 0. Completed when the 0 Pa
        setpoint was accepted and (unless ``immediate``) the read-back shows it. Never
        raises."""
        actions: list[str] = []
        error = ""
        try:
            self._with_reconnect(actions, self.vent)
            actions.append("vent (setpoint 0 Pa)" + (", not waiting" if immediate else ""))
            if not immediate:
                tol = self.vent_tolerance_pa()
                deadline = clock.now() + self.vent_wait
                while abs(self.pressure()[1]) > tol:
                    if clock.now() >= deadline:
                        raise DeviceTimeout(f"pressure not below {tol:g} Pa {self.vent_wait:g} s "
                                            "after venting", device=self.name)
                    clock.sleep(0.02)
        except Exception as exc:  # noqa: BLE001 - the outcome says what failed
            error = _describe(exc)
        readback: dict[str, Readback] = {"setpoint": None, "pressure": None}
        try:
            readback["setpoint"] = float(self.setpoint)
            readback["pressure"] = float(self.pressure()[1])
        except Exception:  # noqa: BLE001 - unreadable: reported as None
            pass
        vented = readback["setpoint"] == 0.0 and (
            immediate or (readback["pressure"] is not None
                          and abs(float(readback["pressure"])) <= self.vent_tolerance_pa()))
        confirmed = tuple(a for a in actions if a == "reconnect" or (a.startswith("vent")
                                                                    and vented))
        return SafeOutcome(self.name, tuple(actions), bool(vented and not error), readback,
                           error, confirmed=confirmed)


class StrainSensor(_Acquisition):
    """A source of the packing's strain (particle tracking on the 2D rig)."""

    @property
    @abc.abstractmethod
    def rate(self) -> float:
        """Frame rate in Hz."""

    @abc.abstractmethod
    def start(self) -> None:
        """Start producing frames."""

    @abc.abstractmethod
    def read(self, timeout: float = 10.0) -> SampleBlock:
        """All frames since the last read (at least one, waiting on the rig clock).
        ``values`` is the global strain ε_g (positive in compression); NaN for a frame whose
        strain could not be measured."""

    @property
    @abc.abstractmethod
    def measurable_range(self) -> tuple[float, float]:
        """(low, high) global strain the sensor can measure (the camera's field: beyond it
        particles leave the view or cannot be told apart)."""

    def set_frame_rate(self, rate: float) -> None:
        """Frames per second (Hz) for the next acquisition, where softrig runs the camera;
        a sensor whose frames come from elsewhere (a tracker writing a file) keeps its own
        rate. Only while stopped."""


#: Attributes a device of some kind reports about its calibration, ranges and limits.
REPORTED_ATTRIBUTES = ("travel_limits", "max_velocity", "referenced", "pressure_range",
                       "limits", "rate", "requested_rate", "v_range", "calibration", "offset",
                       "capacity", "calibration_source", "measurable_range")


def device_report(device: object) -> dict:
    """The :data:`REPORTED_ATTRIBUTES` this device has and can answer now (name → value);
    an attribute whose reading raises (e.g. not connected) is left out. Never raises."""
    out = {}
    for attr in REPORTED_ATTRIBUTES:
        try:
            out[attr] = getattr(device, attr)
        except Exception:  # noqa: BLE001 - not every device kind has every attribute
            pass
    return out


def global_strain(x: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """The paper's global strain ε_g = (1/N) Σ_i −ln(x_i / x_i(0)).

    Args:
        x: particle positions along the compression axis, shape (frames, N) or (N,), measured
            from the membrane (m, > 0).
        x0: positions in the reference frame, shape (N,).
    Returns: ε_g per frame, shape (frames,) or a 0-d array.
    Raises: ValueError for non-positive or non-finite positions.
    """
    x = np.asarray(x, dtype=float)
    x0 = np.asarray(x0, dtype=float)
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(x0))):
        raise ValueError("particle positions contain NaN or inf")
    if np.any(x <= 0) or np.any(x0 <= 0):
        raise ValueError("particle positions must be > 0 (measured from the membrane)")
    return np.mean(-np.log(x / x0), axis=-1)
