"""Protocols as data: segments → an expanded plan of steps → a vectorised setpoint.

A protocol is built from user-level *segments* (the scripting API below) and expanded once
into a flat tuple of :class:`Step` objects with absolute start times. The runner executes the
steps; previews, dry runs and recorders read the plan through :meth:`Protocol.setpoint`.

Units (SI everywhere):
    strain is dimensionless (0.03 = 3 %), time in s, pressure in Pa (gauge, positive =
    compressing), lengths in m, strain rates in 1/s, pressure rates in Pa/s, frequency in Hz.

The setpoint variable depends on the protocol's ``control``:
    ``"strain"`` — the compression strain ε = u / height, measured from the contact point
    (the plan starts at ε = 0, the contact); ``"stress"`` — the applied pressure P in Pa (the
    plan starts at P = 0).

Segments (composable; lists inside lists are flattened)::

    ramp(to, rate)                      constant-rate ramp from the previous value to ``to``
    hold(duration)                      keep the previous value
    cycle(low, high, rate, n, hold_high=0, hold_low=0)
                                        n × (ramp to high, hold, ramp to low, hold)
    pressure_step(to)                   instantaneous pressure change (stress control)
    pressure_hold(duration)             keep the pressure (stress control)
    sine(amplitude, frequency, cycles, offset=0, history_cycles=0)
                                        P(t) = offset + A·(1 − cos 2πf(t − t0)), whole cycles
    repeat(segments, n, wait=0)         the segments n times, ``wait`` s between repetitions

``strain_protocol(name, segments, height)`` / ``stress_protocol(name, segments)`` build a
:class:`Protocol`. Every bad value raises :class:`ProtocolError` (a ``ValueError``) naming the
parameter and the reason.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Iterable, Sequence

import numpy as np

from core.validate import ValidationError, count, finite, non_negative, positive

if TYPE_CHECKING:
    from drivers.rig import Rig

__all__ = [
    "ProtocolError", "Step", "Protocol", "RigCapabilities", "ContactSearch", "rig_capabilities",
    "Segment", "Ramp", "Hold", "Cycle", "PressureStep", "Sine", "Repeat",
    "ramp", "hold", "cycle", "pressure_step", "pressure_hold", "sine", "repeat",
    "strain_protocol", "stress_protocol", "protocol_from_dict", "segment_from_dict",
    "SEGMENT_FIELDS", "CONTACT_FIELDS", "STEP_KINDS", "CONTROLS", "MAX_STEPS",
]

STEP_KINDS = ("ramp", "hold", "step", "sine")
CONTROLS = ("strain", "stress")
#: A plan larger than this is refused (a typo such as ``n = 1e9`` must not eat the memory).
MAX_STEPS = 1_000_000
#: Frames per oscillation cycle recommended for sine protocols (Protocol 8 of the paper).
FRAMES_PER_CYCLE = 120
#: Frame rate recommended for pressure steps (Protocol 7) and stress protocols without
#: oscillation: 10 Hz. A protocol with steps and sines gets the larger of the two needs.
STEP_FRAME_RATE = 10.0


# --------------------------------------------------------------------------------------------
# errors
# --------------------------------------------------------------------------------------------
class ProtocolError(ValueError):
    """A protocol that cannot be built, loaded or run on a rig.

    The message reads ``FILE:LINE: KEY: REASON`` with the parts that are known.

    Attributes:
        reason: what is wrong, in words.
        key: where: a parameter (``"ramp.rate"``), a segment path (``"segment[3].rate"``,
            counting from 0 like Python, nested repeats as ``segment[1].segment[0]``), a
            standard-protocol parameter (``"p2.rate"``) or a plan step (``"step[4]"``).
        param: the bare parameter name when the error is about one (``"rate"``).
        file: the protocol file, when the protocol came from one.
        line: 1-based line number in ``file`` when known.
        problems: for limit violations, every ``(step index, reason)`` found.
    """

    def __init__(self, reason: str, *, key: str | None = None, param: str | None = None,
                 file: str | None = None, line: int | None = None,
                 problems: Sequence[tuple[int, str]] = ()):
        self.reason = reason
        self.key = key
        self.param = param
        self.file = file
        self.line = line
        self.problems = list(problems)
        super().__init__(self._format())

    def _format(self) -> str:
        where = ""
        if self.file:
            where = f"{self.file}:{self.line}: " if self.line else f"{self.file}: "
        key = f"{self.key}: " if self.key else ""
        return f"{where}{key}{self.reason}"

    def located(self, *, file: str | None = None, line: int | None = None,
                key: str | None = None, reason: str | None = None) -> "ProtocolError":
        """A copy with the given location fields filled in (existing ones are replaced)."""
        return ProtocolError(reason if reason is not None else self.reason,
                             key=key if key is not None else self.key, param=self.param,
                             file=file if file is not None else self.file,
                             line=line if line is not None else self.line,
                             problems=self.problems)


# --------------------------------------------------------------------------------------------
# value checks shared by the constructors
# --------------------------------------------------------------------------------------------
def _checked(check: Callable[..., Any], owner: str, param: str, *args: Any,
             **kwargs: Any) -> Any:
    """Run a :mod:`core.validate` check, turning its error into a ProtocolError at
    ``owner.param``."""
    try:
        return check(*args, **kwargs)
    except ValidationError as err:
        raise ProtocolError(err.reason, key=f"{owner}.{param}", param=param) from None


def _number(owner: str, param: str, value: Any, unit: str) -> float:
    return float(_checked(finite, owner, param, value, param, unit=unit))


def _positive(owner: str, param: str, value: Any, unit: str) -> float:
    return float(_checked(positive, owner, param, value, param, unit=unit))


def _non_negative(owner: str, param: str, value: Any, unit: str) -> float:
    return float(_checked(non_negative, owner, param, value, param, unit=unit))


def _count(owner: str, param: str, value: Any, minimum: int) -> int:
    return int(_checked(count, owner, param, value, param, minimum))


def _name(owner: str, value: Any) -> str | None:
    if value is None:
        return None
    if not isinstance(value, str) or not value.strip():
        raise ProtocolError(f"must be a non-empty string, got {value!r}", key=f"{owner}.name",
                            param="name")
    return value


def _flag(owner: str, param: str, value: Any) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ProtocolError(f"must be true or false, got {value!r}", key=f"{owner}.{param}",
                            param=param)
    return bool(value)


def _set(obj: object, **values: object) -> None:
    """Set fields of a frozen dataclass ``obj`` (its checked, normalised values)."""
    for k, v in values.items():
        object.__setattr__(obj, k, v)


# --------------------------------------------------------------------------------------------
# display helpers (labels of steps and describe(); SI stays the stored value)
# --------------------------------------------------------------------------------------------
def _fmt_value(value: float, control: str, unit: bool = True) -> str:
    if control == "strain":
        text = f"{value * 100:.6g}"
        return f"{text} %" if unit else text
    text = f"{value / 1000:.6g}"
    return f"{text} kPa" if unit else text


def _fmt_rate(rate: float, control: str) -> str:
    return f"{rate:.3g} /s" if control == "strain" else f"{rate / 1000:.4g} kPa/s"


def _fmt_time(seconds: float) -> str:
    if seconds >= 3600:
        return f"{seconds:.6g} s = {seconds / 3600:.3g} h"
    if seconds >= 120:
        return f"{seconds:.6g} s = {seconds / 60:.3g} min"
    return f"{seconds:.6g} s"


# --------------------------------------------------------------------------------------------
# the plan
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Step:
    """One step of an expanded plan.

    Attributes:
        name: label of the step, e.g. ``"ramp 1 to 3 %"`` or ``"stage 2/2: cycle 1/4: hold
            3000 s at 4 %"`` (user-given segment names replace or prefix the automatic label).
        kind: ``"ramp"`` (constant rate from ``start`` to ``end``), ``"hold"`` (constant),
            ``"step"`` (instantaneous change of setpoint, ``duration == 0``) or ``"sine"``
            (one full cycle of ``start + amplitude·(1 − cos 2πf(t − t0))``).
        t0: start time in s from the protocol start.
        duration: s (0 for ``"step"``).
        start, end: setpoint at the start / end: strain (dimensionless) under strain control,
            Pa under stress control. For ``"sine"`` both equal the offset.
        rate: |d setpoint / dt| of a ramp in 1/s (strain) or Pa/s (stress); 0 otherwise.
        amplitude: sine amplitude P_a in setpoint units (the peak is ``start + 2·amplitude``).
        frequency: sine frequency in Hz.
        history_only: the data of this step only builds the model's memory and is excluded
            from analysis (preparatory cycles, the first oscillation of Protocol 8).
        segment: index of the top-level segment of ``Protocol.segments`` it came from.
        repeat: repetition index (from 0) inside the innermost enclosing ``repeat()``.
        cycle: cycle index (from 0) inside a ``cycle()`` or ``sine()`` segment.
    """

    name: str
    kind: str
    t0: float
    duration: float
    start: float
    end: float
    rate: float
    amplitude: float = 0.0
    frequency: float = 0.0
    history_only: bool = False
    segment: int = 0
    repeat: int = 0
    cycle: int = 0

    @property
    def t1(self) -> float:
        """End time of the step in s."""
        return self.t0 + self.duration

    @property
    def high(self) -> float:
        """Largest setpoint reached during the step."""
        if self.kind == "sine":
            return self.start + 2.0 * self.amplitude
        return max(self.start, self.end)

    @property
    def low(self) -> float:
        """Smallest setpoint reached during the step (the sine's amplitude is > 0)."""
        return min(self.start, self.end)

    def value(self, t: float | np.ndarray) -> float | np.ndarray:
        """Setpoint of this step at time(s) ``t`` in s (clipped to the step's interval)."""
        tau = np.clip(np.asarray(t, dtype=float) - self.t0, 0.0, self.duration)
        if self.kind == "ramp":
            out = self.start + (self.end - self.start) * (tau / self.duration)
        elif self.kind == "sine":
            out = self.start + self.amplitude * (1.0 - np.cos(2.0 * np.pi * self.frequency * tau))
        elif self.kind == "step":
            out = np.full_like(tau, self.end)
        else:
            out = np.full_like(tau, self.start)
        return float(out) if np.ndim(t) == 0 else out


class _Builder:
    """Walks the segment tree once and lays the steps out in time."""

    def __init__(self, control: str):
        self.control = control
        self.t = 0.0
        self.value = 0.0
        self.steps: list[Step] = []
        self.segment = 0
        self.repeat = 0
        self.prefix: list[str] = []
        self.path: list[str] = []

    def key(self, param: str | None = None) -> str:
        base = ".".join(self.path)
        return f"{base}.{param}" if param else base

    def error(self, reason: str, param: str | None = None) -> ProtocolError:
        return ProtocolError(reason, key=self.key(param), param=param)

    def check_value(self, value: float, param: str) -> None:
        if self.control == "strain" and not 0.0 <= value < 1.0:
            hint = f"; did you mean '{value:g} %'?" if 1.0 <= value < 100.0 else ""
            raise self.error(f"strain {value:g} is outside [0, 1) (strain is dimensionless: "
                             f"0.03 = 3 %; it is measured from the contact point){hint}", param)

    def add(self, kind: str, duration: float, end: float, label: str, *, rate: float = 0.0,
            amplitude: float = 0.0, frequency: float = 0.0, history_only: bool = False,
            cycle: int = 0, start: float | None = None) -> None:
        if len(self.steps) >= MAX_STEPS:
            raise self.error(f"the plan exceeds {MAX_STEPS} steps; reduce the counts")
        name = ": ".join([*self.prefix, label])
        self.steps.append(Step(name=name, kind=kind, t0=self.t, duration=float(duration),
                               start=self.value if start is None else start, end=float(end),
                               rate=float(rate), amplitude=float(amplitude),
                               frequency=float(frequency), history_only=bool(history_only),
                               segment=self.segment, repeat=self.repeat, cycle=cycle))
        self.t += duration
        self.value = float(end)

    def ramp(self, to: float, rate: float, label: str | None, history_only: bool,
             cycle: int = 0) -> None:
        if to == self.value:
            return  # nothing to move: a zero-length ramp is left out of the plan
        auto = (f"ramp {_fmt_value(self.value, self.control, unit=False)} to "
                f"{_fmt_value(to, self.control)}")
        self.add("ramp", abs(to - self.value) / rate, to, label or auto, rate=rate,
                 history_only=history_only, cycle=cycle)

    def hold(self, duration: float, label: str | None, history_only: bool,
             cycle: int = 0) -> None:
        auto = f"hold {duration:g} s at {_fmt_value(self.value, self.control)}"
        self.add("hold", duration, self.value, label or auto, history_only=history_only,
                 cycle=cycle)


# --------------------------------------------------------------------------------------------
# segments
# --------------------------------------------------------------------------------------------
class Segment:
    """Base of the user-level segments. Subclasses are frozen dataclasses that check their
    values on construction and expand into steps."""

    type: str = ""
    controls: tuple[str, ...] = CONTROLS

    def expand(self, b: _Builder) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def to_dict(self) -> dict:
        """The segment as a JSON/TOML-friendly dict of SI values (``segment_from_dict`` reads
        it back)."""
        out: dict[str, Any] = {"type": self.type}
        for key, (kind, required, default) in SEGMENT_FIELDS[self.type].items():
            if key == "type":
                continue
            value = getattr(self, "children" if kind == "children" else key)
            if kind == "children":
                out["segment"] = [child.to_dict() for child in value]
            elif required or value != default:
                out[key] = value
        return out

    def summary(self, control: str) -> str:  # pragma: no cover - abstract
        raise NotImplementedError


def _label(seg: Segment, auto: str) -> str:
    name = getattr(seg, "name", None)
    return f"{name} ({auto})" if name else auto


@dataclass(frozen=True)
class Ramp(Segment):
    """Constant-rate ramp from the previous setpoint to ``to``.

    Args:
        to: target strain (dimensionless, in [0, 1)) or pressure in Pa.
        rate: |rate| in 1/s (strain) or Pa/s (pressure), > 0. The stage speed is
            ``rate · height`` m/s.
    """

    to: float
    rate: float
    name: str | None = None
    history_only: bool = False
    type = "ramp"

    def __post_init__(self) -> None:
        _set(self, to=_number("ramp", "to", self.to, "strain or Pa"),
             rate=_positive("ramp", "rate", self.rate, "1/s or Pa/s"),
             name=_name("ramp", self.name),
             history_only=_flag("ramp", "history_only", self.history_only))

    def expand(self, b: _Builder) -> None:
        b.check_value(self.to, "to")
        b.ramp(self.to, self.rate, self.name, self.history_only)

    def summary(self, control: str) -> str:
        return _label(self, f"ramp to {_fmt_value(self.to, control)} at "
                            f"{_fmt_rate(self.rate, control)}")


@dataclass(frozen=True)
class Hold(Segment):
    """Keep the previous setpoint for ``duration`` s (> 0). ``pressure_hold`` is the same
    segment restricted to stress control."""

    duration: float
    name: str | None = None
    history_only: bool = False
    pressure: bool = False

    def __post_init__(self) -> None:
        owner = self.type
        _set(self, duration=_positive(owner, "duration", self.duration, "s"),
             name=_name(owner, self.name),
             history_only=_flag(owner, "history_only", self.history_only),
             pressure=bool(self.pressure))

    @property
    def type(self) -> str:  # type: ignore[override]
        return "pressure_hold" if self.pressure else "hold"

    @property
    def controls(self) -> tuple[str, ...]:  # type: ignore[override]
        return ("stress",) if self.pressure else CONTROLS

    def expand(self, b: _Builder) -> None:
        b.hold(self.duration, self.name, self.history_only)

    def summary(self, control: str) -> str:
        return _label(self, f"hold {self.duration:.6g} s")


@dataclass(frozen=True)
class Cycle(Segment):
    """``n`` × (ramp to ``high``, hold ``hold_high`` s, ramp to ``low``, hold ``hold_low`` s),
    starting from the previous setpoint (the first ramp goes from there to ``high``).

    Args:
        low, high: the two turning points (strain or Pa), ``low < high``.
        rate: ramp rate in 1/s or Pa/s, > 0.
        n: number of cycles, >= 1.
        hold_high, hold_low: waits at the turning points in s, >= 0 (0 = no wait).
    """

    low: float
    high: float
    rate: float
    n: int
    hold_high: float = 0.0
    hold_low: float = 0.0
    name: str | None = None
    history_only: bool = False
    type = "cycle"

    def __post_init__(self) -> None:
        low = _number("cycle", "low", self.low, "strain or Pa")
        high = _number("cycle", "high", self.high, "strain or Pa")
        if not low < high:
            raise ProtocolError(f"must be below high ({high:g}), got {low:g}",
                                key="cycle.low", param="low")
        _set(self, low=low, high=high, rate=_positive("cycle", "rate", self.rate, "1/s or Pa/s"),
             n=_count("cycle", "n", self.n, 1),
             hold_high=_non_negative("cycle", "hold_high", self.hold_high, "s"),
             hold_low=_non_negative("cycle", "hold_low", self.hold_low, "s"),
             name=_name("cycle", self.name),
             history_only=_flag("cycle", "history_only", self.history_only))

    def expand(self, b: _Builder) -> None:
        b.check_value(self.low, "low")
        b.check_value(self.high, "high")
        if self.name:
            b.prefix.append(self.name)
        for i in range(self.n):
            b.prefix.append(f"cycle {i + 1}/{self.n}")
            b.ramp(self.high, self.rate, None, self.history_only, cycle=i)
            if self.hold_high > 0:
                b.hold(self.hold_high, None, self.history_only, cycle=i)
            b.ramp(self.low, self.rate, None, self.history_only, cycle=i)
            if self.hold_low > 0:
                b.hold(self.hold_low, None, self.history_only, cycle=i)
            b.prefix.pop()
        if self.name:
            b.prefix.pop()

    def summary(self, control: str) -> str:
        waits = ""
        if self.hold_high or self.hold_low:
            waits = f", waits {self.hold_high:g} s / {self.hold_low:g} s"
        return _label(self, f"{self.n} × cycle {_fmt_value(self.low, control, unit=False)} ↔ "
                            f"{_fmt_value(self.high, control)} at "
                            f"{_fmt_rate(self.rate, control)}{waits}")


@dataclass(frozen=True)
class PressureStep(Segment):
    """Instantaneous change of the pressure setpoint to ``to`` Pa (stress control only)."""

    to: float
    name: str | None = None
    history_only: bool = False
    type = "pressure_step"
    controls = ("stress",)

    def __post_init__(self) -> None:
        _set(self, to=_number("pressure_step", "to", self.to, "Pa"),
             name=_name("pressure_step", self.name),
             history_only=_flag("pressure_step", "history_only", self.history_only))

    def expand(self, b: _Builder) -> None:
        if self.to == b.value:
            return
        auto = (f"step {_fmt_value(b.value, 'stress', unit=False)} to "
                f"{_fmt_value(self.to, 'stress')}")
        b.add("step", 0.0, self.to, self.name or auto, history_only=self.history_only)

    def summary(self, control: str) -> str:
        return _label(self, f"pressure step to {_fmt_value(self.to, 'stress')}")


@dataclass(frozen=True)
class Sine(Segment):
    """Whole cycles of P(t) = offset + A·(1 − cos 2πf(t − t0)) (the paper's Eq. for Protocol
    8 with offset 0: P(t) = −P_a cos(2πft) + P_a). Stress control only.

    Args:
        amplitude: A = P_a in Pa, > 0 (the pressure swings between offset and offset + 2A).
        frequency: f in Hz, > 0.
        cycles: analysed cycles, >= 1.
        offset: pressure at the start and end of each cycle in Pa; the setpoint before the
            sine must already be there (add a ``pressure_step`` if it is not).
        history_cycles: extra cycles played *first* and flagged ``history_only`` (they build
            the model's memory), >= 0. The segment lasts (history_cycles + cycles) / f s.
    """

    amplitude: float
    frequency: float
    cycles: int
    offset: float = 0.0
    history_cycles: int = 0
    name: str | None = None
    type = "sine"
    controls = ("stress",)

    def __post_init__(self) -> None:
        _set(self, amplitude=_positive("sine", "amplitude", self.amplitude, "Pa"),
             frequency=_positive("sine", "frequency", self.frequency, "Hz"),
             cycles=_count("sine", "cycles", self.cycles, 1),
             offset=_number("sine", "offset", self.offset, "Pa"),
             history_cycles=_count("sine", "history_cycles", self.history_cycles, 0),
             name=_name("sine", self.name))

    def expand(self, b: _Builder) -> None:
        if abs(b.value - self.offset) > 1e-9 * max(1.0, abs(self.offset)):
            raise b.error(f"the sine starts at its offset {self.offset:g} Pa but the setpoint "
                          f"before it is {b.value:g} Pa; add pressure_step({self.offset:g}) "
                          f"before it", "offset")
        total = self.history_cycles + self.cycles
        if self.name:
            b.prefix.append(self.name)
        for k in range(total):
            label = f"sine {k + 1}/{total}" + (" (history)" if k < self.history_cycles else "")
            b.add("sine", 1.0 / self.frequency, self.offset, label, amplitude=self.amplitude,
                  frequency=self.frequency, history_only=k < self.history_cycles, cycle=k,
                  start=self.offset)
        if self.name:
            b.prefix.pop()

    def summary(self, control: str) -> str:
        hist = f" (+{self.history_cycles} history first)" if self.history_cycles else ""
        off = f" around offset {_fmt_value(self.offset, 'stress')}" if self.offset else ""
        return _label(self, f"{self.cycles} sine cycles{hist}, P_a = "
                            f"{_fmt_value(self.amplitude, 'stress')}, f = {self.frequency:.4g} Hz"
                            f" (period {1 / self.frequency:.6g} s){off}")


@dataclass(frozen=True)
class Repeat(Segment):
    """The ``children`` segments ``n`` times, with a hold of ``wait`` s between repetitions
    (not after the last). Also serves as a named group (``n = 1``)."""

    children: tuple[Segment, ...]
    n: int
    wait: float = 0.0
    name: str | None = None
    type = "repeat"

    def __post_init__(self) -> None:
        children = tuple(_flatten(self.children, "repeat.segments"))
        if not children:
            raise ProtocolError("needs at least one segment", key="repeat.segments",
                                param="segments")
        _set(self, children=children, n=_count("repeat", "n", self.n, 1),
             wait=_non_negative("repeat", "wait", self.wait, "s"), name=_name("repeat", self.name))

    def expand(self, b: _Builder) -> None:
        outer = b.repeat
        for r in range(self.n):
            b.repeat = r
            b.prefix.append(f"{self.name or 'repeat'} {r + 1}/{self.n}" if self.n > 1
                            else (self.name or "group"))
            for j, child in enumerate(self.children):
                b.path.append(f"segment[{j}]")
                _expand(child, b)
                b.path.pop()
            if self.wait > 0 and r < self.n - 1:
                b.hold(self.wait, f"wait {self.wait:g} s at {_fmt_value(b.value, b.control)}",
                       False)
            b.prefix.pop()
        b.repeat = outer

    def summary(self, control: str) -> str:
        if self.n == 1:
            return _label(self, f"group of {len(self.children)} segments")
        wait = f", wait {self.wait:.6g} s between" if self.wait else ""
        return _label(self, f"repeat {self.n} ×{wait}")


def _count_steps(seg: Segment) -> int:
    """Upper bound of the number of steps a segment expands into (checked before expanding)."""
    if isinstance(seg, Cycle):
        return 4 * seg.n
    if isinstance(seg, Sine):
        return seg.cycles + seg.history_cycles
    if isinstance(seg, Repeat):
        return seg.n * sum(_count_steps(c) for c in seg.children) + seg.n - 1
    return 1


def _expand(seg: Segment, b: _Builder) -> None:
    if b.control not in seg.controls:
        raise b.error(f"a {seg.type} segment needs a stress-controlled protocol; this one is "
                      f"{b.control}-controlled" + ("; use hold" if seg.type == "pressure_hold"
                                                   else ""))
    seg.expand(b)


def _flatten(items: Any, key: str) -> Iterable[Segment]:
    if isinstance(items, Segment):
        yield items
        return
    if isinstance(items, (str, bytes)) or not isinstance(items, Iterable):
        raise ProtocolError(f"expected segments (ramp(), hold(), ...), got {items!r}", key=key,
                            param="segments")
    for item in items:
        if isinstance(item, Segment):
            yield item
        elif isinstance(item, (list, tuple)):
            yield from _flatten(item, key)
        else:
            raise ProtocolError(f"expected a segment (ramp(), hold(), ...), got {item!r}",
                                key=key, param="segments")


# --------------------------------------------------------------------------------------------
# the scripting API: constructors
# --------------------------------------------------------------------------------------------
def ramp(to: float, rate: float, name: str | None = None, *,
         history_only: bool = False) -> Ramp:
    """Constant-rate ramp from the previous setpoint to ``to`` (strain, or Pa under stress
    control) at ``rate`` > 0 (1/s, or Pa/s)."""
    return Ramp(to, rate, name, history_only)


def hold(duration: float, name: str | None = None, *, history_only: bool = False) -> Hold:
    """Keep the setpoint for ``duration`` s (> 0)."""
    return Hold(duration, name, history_only)


def cycle(low: float, high: float, rate: float, n: int, hold_high: float = 0.0,
          hold_low: float = 0.0, name: str | None = None, *, history_only: bool = False) -> Cycle:
    """``n`` triangular cycles between ``low`` and ``high`` at ``rate`` with optional waits
    (s) at the turning points; see :class:`Cycle`."""
    return Cycle(low, high, rate, n, hold_high, hold_low, name, history_only)


def pressure_step(to: float, name: str | None = None, *, history_only: bool = False
                  ) -> PressureStep:
    """Instantaneous pressure change to ``to`` Pa (stress control)."""
    return PressureStep(to, name, history_only)


def pressure_hold(duration: float, name: str | None = None, *,
                  history_only: bool = False) -> Hold:
    """Keep the pressure for ``duration`` s (> 0) (stress control)."""
    return Hold(duration, name, history_only, pressure=True)


def sine(amplitude: float, frequency: float, cycles: int, offset: float = 0.0,
         history_cycles: int = 0, name: str | None = None) -> Sine:
    """Whole cycles of P = offset + amplitude·(1 − cos 2πf t), amplitude in Pa, f in Hz; the
    first ``history_cycles`` extra cycles are flagged history-only. See :class:`Sine`."""
    return Sine(amplitude, frequency, cycles, offset, history_cycles, name)


def repeat(segments: Segment | Sequence, n: int, wait: float = 0.0,
           name: str | None = None) -> Repeat:
    """``segments`` ``n`` times (>= 1) with ``wait`` s (>= 0) between repetitions."""
    return Repeat(tuple(_flatten(segments, "repeat.segments")), n, wait, name)


# --------------------------------------------------------------------------------------------
# rig limits and contact finding
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RigCapabilities:
    """What the rig can do, for :meth:`Protocol.validate`. ``None`` = not checked.

    Attributes:
        max_strain: largest strain the stage can reach from the contact point
            (travel below contact / packing height), dimensionless.
        max_rate: largest strain rate in 1/s (stage max velocity / packing height).
        pressure_range: (low, high) gauge pressure in Pa the controller can set.
    """

    max_strain: float | None = None
    max_rate: float | None = None
    pressure_range: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if self.max_strain is not None:
            _set(self, max_strain=_positive("limits", "max_strain", self.max_strain, "strain"))
        if self.max_rate is not None:
            _set(self, max_rate=_positive("limits", "max_rate", self.max_rate, "1/s"))
        if self.pressure_range is not None:
            try:
                lo, hi = self.pressure_range
            except (TypeError, ValueError):
                raise ProtocolError(f"must be (low, high) in Pa, got {self.pressure_range!r}",
                                    key="limits.pressure_range",
                                    param="pressure_range") from None
            lo = _number("limits", "pressure_range", lo, "Pa")
            hi = _number("limits", "pressure_range", hi, "Pa")
            if not lo < hi:
                raise ProtocolError(f"low must be below high, got ({lo:g}, {hi:g})",
                                    key="limits.pressure_range", param="pressure_range")
            _set(self, pressure_range=(lo, hi))

    @classmethod
    def for_stage(cls, travel: float, max_velocity: float, height: float,
                  pressure_range: tuple[float, float] | None = None) -> "RigCapabilities":
        """Limits of a strain rig: ``travel`` m available below the contact point,
        ``max_velocity`` m/s, packing ``height`` m."""
        height = _positive("limits", "height", height, "m")
        return cls(max_strain=_positive("limits", "travel", travel, "m") / height,
                   max_rate=_positive("limits", "max_velocity", max_velocity, "m/s") / height,
                   pressure_range=pressure_range)


@dataclass(frozen=True)
class DeviceRanges:
    """What a rig's devices report that bounds a protocol (SI; None = not reported).

    Attributes:
        roles: the rig's device roles.
        travel_limits: the stage's (min, max) position, m.
        max_velocity: the stage's maximum velocity, m/s.
        pressure_limits: the pressure controller's software (low, high) limits, Pa.
    """

    roles: frozenset[str]
    travel_limits: tuple[float, float] | None = None
    max_velocity: float | None = None
    pressure_limits: tuple[float, float] | None = None

    @classmethod
    def read(cls, rig: "Rig", control: str) -> "DeviceRanges":
        """Read from a connected rig the ranges a protocol of ``control`` needs (the stage's
        for strain control, the pressure controller's for stress control). Device errors
        propagate."""
        roles = frozenset(rig.devices)
        if control == "strain" and "stage" in roles:
            lo, hi = rig.stage.travel_limits
            return cls(roles, travel_limits=(float(lo), float(hi)),
                       max_velocity=float(rig.stage.max_velocity))
        if control == "stress" and "pressure" in roles:
            lo, hi = rig.pressure.limits
            return cls(roles, pressure_limits=(float(lo), float(hi)))
        return cls(roles)


def rig_capabilities(rig: "Rig | DeviceRanges", protocol: "Protocol", *,
                     contact_position: float | None = None) -> RigCapabilities:
    """What ``rig`` (a connected rig, or the :class:`DeviceRanges` its devices reported) can
    do for ``protocol``.

    Strain control: ``max_strain`` = travel below the contact / packing height, where the
    travel is ``max - contact_position`` of the stage's travel limits when the contact is
    known, else the whole travel ``max - min`` (an upper bound: the runner re-checks with the
    measured contact); ``max_rate`` = stage max velocity / height. Without a packing height
    both stay ``None``. Stress control: ``pressure_range`` = the controller's software limits.

    Raises: ProtocolError when the rig lacks a device the protocol needs, or ValueError when
    ``DeviceRanges`` lack what it needs; device errors propagate (read the limits after
    ``rig.connect()``).
    """
    roles = rig.roles if isinstance(rig, DeviceRanges) else frozenset(rig.devices)
    missing = [r for r in protocol.required_roles if r not in roles]
    if missing:
        raise ProtocolError(f"protocol {protocol.name!r} needs "
                            f"{' + '.join(protocol.required_roles)} but the rig has no "
                            f"{', '.join(missing)} device")
    height = protocol.height
    if protocol.control == "strain" and height is None:
        return RigCapabilities()
    ranges = rig if isinstance(rig, DeviceRanges) else DeviceRanges.read(rig, protocol.control)
    if protocol.control == "strain" and height is not None:
        if ranges.travel_limits is None or ranges.max_velocity is None:
            raise ValueError("the stage's travel limits and maximum velocity are not known")
        lo, hi = ranges.travel_limits
        travel = hi - (lo if contact_position is None else contact_position)
        if travel <= 0:
            raise ProtocolError(f"no stage travel left below the contact (travel limits "
                                f"{lo:g}..{hi:g} m, contact at {contact_position} m)")
        return RigCapabilities.for_stage(travel, ranges.max_velocity, height)
    if ranges.pressure_limits is None:
        raise ValueError("the pressure controller's limits are not known")
    return RigCapabilities(pressure_range=ranges.pressure_limits)


@dataclass(frozen=True)
class ContactSearch:
    """How to find the contact point (the paper's "Initialization of the experiment").

    The runner approaches at ``rate · l_init`` m/s until the force exceeds ``threshold`` N
    (giving up after ``max_travel`` m), records the contact position, indents ``indent`` m
    further, waits ``dwell`` s and returns to the start position; this ``cycles`` times (the
    paper: 3 cycles "to find a consistent point of contact"), then lets the packing relax
    ``relax`` s. Strain is measured from the contact position relative to the packing height.

    Attributes:
        rate: approach strain rate in 1/s relative to the rough height l_init (paper: 2e-3).
        threshold: contact force in N (default 0.05 N: a few times a load cell's noise).
        max_travel: search range in m (default 10 mm; the paper's gap is 2–3 mm).
        indent: indentation after contact in m (paper: 6–7 mm; default 6.5 mm).
        dwell: wait at the indentation in s (paper: 10 s).
        cycles: indentation cycles (paper: 3).
        relax: relaxation after the search in s (paper: "at least 1 hour", 3600 s).
    """

    rate: float = 2e-3
    threshold: float = 0.05
    max_travel: float = 10e-3
    indent: float = 6.5e-3
    dwell: float = 10.0
    cycles: int = 3
    relax: float = 3600.0

    def __post_init__(self) -> None:
        _set(self, rate=_positive("contact", "rate", self.rate, "1/s"),
             threshold=_positive("contact", "threshold", self.threshold, "N"),
             max_travel=_positive("contact", "max_travel", self.max_travel, "m"),
             indent=_non_negative("contact", "indent", self.indent, "m"),
             dwell=_non_negative("contact", "dwell", self.dwell, "s"),
             cycles=_count("contact", "cycles", self.cycles, 1),
             relax=_non_negative("contact", "relax", self.relax, "s"))

    def speed(self, l_init: float) -> float:
        """Approach speed in m/s for a rough packing height ``l_init`` in m."""
        return self.rate * _positive("contact", "l_init", l_init, "m")

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in CONTACT_FIELDS}


#: key → dimension of the ``[contact]`` table (see :mod:`core.units`).
CONTACT_FIELDS = {"rate": "rate", "threshold": "force", "max_travel": "length",
                  "indent": "length", "dwell": "time", "cycles": "count", "relax": "time"}


# --------------------------------------------------------------------------------------------
# the protocol
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _StepTable:
    """The plan's steps as arrays (one entry per step) for vectorised setpoint evaluation:
    start times and durations in s, start/end/amplitude in setpoint units, frequency in Hz,
    ``kind`` as an index into ``STEP_KINDS``, ``history_only`` flags."""

    t0: np.ndarray
    duration: np.ndarray
    start: np.ndarray
    end: np.ndarray
    amplitude: np.ndarray
    frequency: np.ndarray
    kind: np.ndarray
    history_only: np.ndarray

    @classmethod
    def of(cls, steps: Sequence[Step]) -> "_StepTable":
        return cls(t0=np.array([s.t0 for s in steps]),
                   duration=np.array([s.duration for s in steps]),
                   start=np.array([s.start for s in steps]),
                   end=np.array([s.end for s in steps]),
                   amplitude=np.array([s.amplitude for s in steps]),
                   frequency=np.array([s.frequency for s in steps]),
                   kind=np.array([STEP_KINDS.index(s.kind) for s in steps]),
                   history_only=np.array([s.history_only for s in steps], dtype=bool))


@dataclass(frozen=True)
class Protocol:
    """An expanded, validated protocol. Build it with :func:`strain_protocol`,
    :func:`stress_protocol`, :func:`protocols.standard` or a protocol file.

    Attributes:
        name: short name (``"p1"``, a file stem, ...).
        title: one-line description.
        control: ``"strain"`` (stage + force sensor) or ``"stress"`` (pressure controller +
            strain sensor).
        height: packing height in m (strain control; ``None`` when measured at contact).
        segments: the user-level segments, a tuple.
        params: every parameter with its SI value, for the run metadata.
        frame_rate: recommended frame rate of the strain camera in Hz (stress control; by
            default 120 frames per cycle of the fastest sine, at least 10 Hz when the plan
            has pressure steps or no sine); ``None`` for strain control.
        origin: where it came from (``"standard"``, a file path, ``None``).
        contact: how to find the contact point, if the protocol says so.
        steps: the expanded plan (computed once).

    ``source()`` returns the JSON-able dict a run records to re-run it exactly
    (``protocols.protocol_from_source``); ``to_dict()`` is the same dict.
    """

    name: str
    title: str
    control: str
    height: float | None
    segments: tuple
    params: dict = field(default_factory=dict, hash=False)
    frame_rate: float | None = None
    origin: str | None = None
    contact: ContactSearch | None = None
    steps: tuple[Step, ...] = field(init=False, repr=False)
    _table: _StepTable = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise ProtocolError(f"must be a non-empty string, got {self.name!r}",
                                key="protocol.name", param="name")
        if self.control not in CONTROLS:
            raise ProtocolError(f"must be 'strain' or 'stress', got {self.control!r}",
                                key="protocol.control", param="control")
        title = self.title if self.title else self.name
        height = self.height
        if height is not None:
            if self.control == "stress":
                raise ProtocolError("a stress-controlled protocol has no packing height",
                                    key="protocol.height", param="height")
            height = _positive("protocol", "height", height, "m")
        frame_rate = self.frame_rate
        if frame_rate is not None:
            if self.control == "strain":
                raise ProtocolError("a strain-controlled protocol has no camera frame rate",
                                    key="protocol.frame_rate", param="frame_rate")
            frame_rate = _positive("protocol", "frame_rate", frame_rate, "Hz")
        if self.contact is not None and not isinstance(self.contact, ContactSearch):
            raise ProtocolError(f"must be a ContactSearch, got {self.contact!r}",
                                key="protocol.contact", param="contact")
        segments = tuple(_flatten(self.segments, "protocol.segments"))
        if not segments:
            raise ProtocolError("needs at least one segment", key="protocol.segments",
                                param="segments")
        planned = sum(_count_steps(seg) for seg in segments)
        if planned > MAX_STEPS:
            raise ProtocolError(f"the plan would have {planned} steps (more than {MAX_STEPS});"
                                f" reduce the counts", key="protocol.segments",
                                param="segments")
        b = _Builder(self.control)
        for i, seg in enumerate(segments):
            b.segment = i
            b.path = [f"segment[{i}]"]
            _expand(seg, b)
        if not b.steps:
            raise ProtocolError("the plan is empty (every segment starts where it ends)",
                                key="protocol.segments", param="segments")
        steps = tuple(b.steps)
        if self.control == "stress" and frame_rate is None:
            needs = [FRAMES_PER_CYCLE * s.frequency for s in steps if s.kind == "sine"]
            if not needs or any(s.kind == "step" for s in steps):
                needs.append(STEP_FRAME_RATE)
            frame_rate = max(needs)
        params = dict(self.params)
        if self.control == "strain":
            params["height"] = height
        else:
            params["frame_rate"] = frame_rate
        _set(self, title=title, height=height, frame_rate=frame_rate, segments=segments,
             steps=steps, params=params)
        _set(self, _table=_StepTable.of(steps))

    # ---------------------------------------------------------------- derived quantities
    @property
    def duration(self) -> float:
        """Total duration of the plan in s."""
        return self.steps[-1].t1

    @property
    def required_roles(self) -> tuple[str, ...]:
        """Device roles the protocol needs: ("stage", "force") or ("pressure", "strain")."""
        return ("stage", "force") if self.control == "strain" else ("pressure", "strain")

    @property
    def peak(self) -> float:
        """Largest setpoint of the plan (strain, or Pa)."""
        return max(s.high for s in self.steps)

    @property
    def minimum(self) -> float:
        """Smallest setpoint of the plan (strain, or Pa); the plan starts at 0."""
        return min(0.0, min(s.low for s in self.steps))

    @property
    def unit(self) -> str:
        """Unit of the setpoint: ``"1"`` (strain) or ``"Pa"``."""
        return "1" if self.control == "strain" else "Pa"

    def step_index(self, t: float | np.ndarray) -> int | np.ndarray:
        """Index into ``steps`` of the step running at time(s) ``t`` (s). At a boundary the
        later step is chosen; before 0 it is 0 and after the end the last step."""
        idx = self._index(np.asarray(t, dtype=float))
        return int(idx) if np.ndim(t) == 0 else idx

    def _index(self, t: np.ndarray) -> np.ndarray:
        return np.clip(np.searchsorted(self._table.t0, t, side="right") - 1, 0,
                       len(self.steps) - 1)

    def setpoint(self, t: float | np.ndarray) -> float | np.ndarray:
        """Planned setpoint at time(s) ``t`` in s (vectorised; any shape).

        Strain (dimensionless) under strain control, pressure in Pa under stress control.
        Right-continuous at pressure steps; 0 before the start; the final value after the end.
        """
        t_arr = np.asarray(t, dtype=float)
        idx = self._index(t_arr)
        tab = self._table
        dur = tab.duration[idx]
        tau = np.clip(t_arr - tab.t0[idx], 0.0, dur)
        start, end, kind = tab.start[idx], tab.end[idx], tab.kind[idx]
        frac = np.divide(tau, dur, out=np.ones_like(tau), where=dur > 0)
        out = np.where(kind == 0, start + (end - start) * frac, start)  # ramp / hold
        out = np.where(kind == 2, end, out)                              # step
        sine_val = start + tab.amplitude[idx] * (1.0 - np.cos(2.0 * np.pi * tab.frequency[idx]
                                                               * tau))
        out = np.where(kind == 3, sine_val, out)
        out = np.where(t_arr < 0.0, 0.0, out)  # every plan starts from 0
        return float(out) if np.ndim(t) == 0 else out

    def history_mask(self, t: float | np.ndarray) -> bool | np.ndarray:
        """True where time(s) ``t`` (s) fall in a history-only step."""
        mask = self._table.history_only[self._index(np.asarray(t, dtype=float))]
        return bool(mask) if np.ndim(t) == 0 else mask

    def preview(self, n: int = 2000) -> tuple[np.ndarray, np.ndarray]:
        """(t in s, setpoint) for plotting: every step boundary (a pressure step appears as
        two points at the same time) plus ``n`` evenly spaced samples."""
        grid = np.linspace(0.0, self.duration, max(int(n), 2))
        bounds = np.array([s.t0 for s in self.steps] + [self.duration])
        t = np.unique(np.concatenate([grid, bounds]))
        v = np.asarray(self.setpoint(t))
        jumps = [s for s in self.steps if s.kind == "step"]
        if jumps:
            t = np.concatenate([t, [s.t0 for s in jumps]])
            v = np.concatenate([v, [s.start for s in jumps]])
            order = np.lexsort((np.concatenate([np.ones(len(t) - len(jumps)),
                                                np.zeros(len(jumps))]), t))
            t, v = t[order], v[order]
        return t, v

    def segment_times(self) -> list[tuple[float, float]]:
        """(start, end) in s of every top-level segment (both equal if it left no step)."""
        spans: dict[int, tuple[float, float]] = {}
        for s in self.steps:  # steps are in time order, grouped by segment
            spans[s.segment] = (spans.get(s.segment, (s.t0,))[0], s.t1)
        out = []
        t = 0.0
        for i in range(len(self.segments)):
            if i in spans:
                out.append(spans[i])
                t = spans[i][1]
            else:
                out.append((t, t))
        return out

    # ---------------------------------------------------------------- validation
    def validate(self, limits: RigCapabilities) -> "Protocol":
        """Check the plan against what the rig can do before anything moves.

        Strain control: every strain <= ``limits.max_strain`` and every ramp rate <=
        ``limits.max_rate``. Stress control: every pressure within ``limits.pressure_range``.
        Limits set to ``None`` are not checked.

        Returns: ``self``. Raises: ProtocolError naming the first offending step with its
        reason; ``problems`` lists all of them.
        """
        problems: list[tuple[int, str]] = []
        tol = 1e-12
        for i, s in enumerate(self.steps):
            where = f"step[{i}] '{s.name}' (segment {s.segment}, t = {s.t0:g} s)"
            if self.control == "strain":
                if limits.max_strain is not None and s.high > limits.max_strain * (1 + tol):
                    depth = (f" = {s.high * self.height * 1e3:.4g} mm"
                             if self.height else "")
                    problems.append((i, f"{where}: strain {s.high:.6g}{depth} exceeds the "
                                        f"rig's maximum {limits.max_strain:.6g} (travel / "
                                        f"packing height)"))
                if (limits.max_rate is not None and s.kind == "ramp"
                        and s.rate > limits.max_rate * (1 + tol)):
                    problems.append((i, f"{where}: strain rate {s.rate:.4g} /s exceeds the "
                                        f"rig's maximum {limits.max_rate:.4g} /s (stage max "
                                        f"velocity / packing height)"))
            elif limits.pressure_range is not None:
                lo, hi = limits.pressure_range
                if s.high > hi * (1 + tol) + tol or s.low < lo - tol * (1 + abs(lo)):
                    bad = s.high if s.high > hi else s.low
                    problems.append((i, f"{where}: pressure {bad:.6g} Pa is outside the "
                                        f"controller's range [{lo:.6g}, {hi:.6g}] Pa"))
        if problems:
            i, first = problems[0]
            reason = first if len(problems) == 1 else (
                f"{first} (and {len(problems) - 1} more step(s) beyond the limits)")
            raise ProtocolError(f"protocol {self.name!r}: {reason}", problems=problems)
        return self

    # ---------------------------------------------------------------- text and dicts
    def describe(self) -> str:
        """Human-readable summary: header, parameters and the segments with their times."""
        roles = " + ".join(self.required_roles)
        lines = [f"{self.name} — {self.title}",
                 f"  control: {self.control} ({roles})"]
        if self.height is not None:
            lines.append(f"  packing height: {self.height * 1e3:.6g} mm")
        peak = _fmt_value(self.peak, self.control)
        if self.control == "strain" and self.height:
            peak += f" (depth {self.peak * self.height * 1e3:.4g} mm)"
        lines.append(f"  duration: {_fmt_time(self.duration)}   peak: {peak}   "
                     f"steps: {len(self.steps)}")
        if self.frame_rate is not None:
            lines.append(f"  camera frame rate: {self.frame_rate:.4g} Hz")
        if self.contact is not None:
            c = self.contact
            lines.append(f"  contact search: approach at {c.rate:g} /s × l_init until "
                         f"{c.threshold:g} N, {c.cycles} × indent {c.indent * 1e3:g} mm for "
                         f"{c.dwell:g} s, then relax {c.relax:g} s")
        # ``number`` identifies a standard protocol for the record; its name already says it
        params = {k: v for k, v in self.params.items() if k != "number"}
        if params:
            shown = ", ".join(f"{k}={_short(v)}" for k, v in params.items())
            lines.append(f"  parameters (SI): {shown}")
        lines.append("  segments:")
        for i, (seg, (t0, t1)) in enumerate(zip(self.segments, self.segment_times())):
            flags = [s.history_only for s in self.steps if s.segment == i]
            hist = ("  [history only]" if flags and all(flags) else
                    f"  [{sum(flags)} of {len(flags)} steps history only]" if any(flags) else "")
            lines.append(f"    [{i}] {t0:10.6g} s – {t1:10.6g} s  ({t1 - t0:.6g} s)  "
                         f"{seg.summary(self.control)}{hist}")
            if isinstance(seg, Repeat):
                lines.extend(_describe_children(seg, self.control, depth=3))
        return "\n".join(lines)

    def source(self) -> dict:
        """What a run records to re-run this protocol exactly: :meth:`to_dict` (JSON-able;
        ``protocols.protocol_from_source`` rebuilds the protocol from it, no file needed)."""
        return self.to_dict()

    def to_dict(self) -> dict:
        """JSON-friendly dict (SI values) that :func:`protocol_from_dict` turns back into an
        identical protocol."""
        return {"name": self.name, "title": self.title, "control": self.control,
                "height": self.height, "frame_rate": self.frame_rate, "origin": self.origin,
                "params": {k: (list(v) if isinstance(v, tuple) else v)
                           for k, v in self.params.items()},
                "contact": self.contact.to_dict() if self.contact else None,
                "segments": [seg.to_dict() for seg in self.segments],
                "duration": self.duration}


def _short(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_short(x) for x in v) + "]"
    return str(v)


def _describe_children(seg: Repeat, control: str, depth: int) -> list[str]:
    out = []
    for child in seg.children:
        out.append("  " * depth + "- " + child.summary(control))
        if isinstance(child, Repeat):
            out.extend(_describe_children(child, control, depth + 1))
    return out


def strain_protocol(name: str, segments: Sequence, height: float | None = None, *,
                    title: str | None = None, contact: ContactSearch | None = None,
                    origin: str | None = None, **params: Any) -> Protocol:
    """A strain-controlled protocol (stage + force sensor) starting at strain 0 (contact).

    Args:
        name: short name; segments: ramp/hold/cycle/repeat segments (nested lists allowed);
        height: packing height in m (None when it is measured at contact);
        title: one-line description; contact: contact-finding settings;
        params: extra parameters (SI) recorded in ``Protocol.params``.
    """
    return Protocol(name=name, title=title or name, control="strain", height=height,
                    segments=tuple(_flatten(segments, "protocol.segments")),
                    params={"height": height, **params}, origin=origin, contact=contact)


def stress_protocol(name: str, segments: Sequence, *, title: str | None = None,
                    frame_rate: float | None = None, origin: str | None = None,
                    **params: Any) -> Protocol:
    """A stress-controlled protocol (pressure controller + strain sensor) starting at 0 Pa.

    Args:
        frame_rate: recommended camera rate in Hz (default: 120 frames per cycle of the
            fastest sine, at least 10 Hz with pressure steps or without sines);
        params: extra parameters (SI) for the metadata.
    """
    return Protocol(name=name, title=title or name, control="stress", height=None,
                    segments=tuple(_flatten(segments, "protocol.segments")),
                    params=dict(params), frame_rate=frame_rate, origin=origin)


# --------------------------------------------------------------------------------------------
# dict form (shared by JSON metadata and protocol files)
# --------------------------------------------------------------------------------------------
#: type → key → (kind, required, default). Kinds: "value" (strain or Pa by control),
#: "value_rate" (1/s or Pa/s by control), "pressure", "time", "frequency", "count", "bool",
#: "str", "children" (the nested ``segment`` list of a repeat).
SEGMENT_FIELDS: dict[str, dict[str, tuple[str, bool, Any]]] = {
    "ramp": {"to": ("value", True, None), "rate": ("value_rate", True, None),
             "name": ("str", False, None), "history_only": ("bool", False, False)},
    "hold": {"duration": ("time", True, None), "name": ("str", False, None),
             "history_only": ("bool", False, False)},
    "cycle": {"low": ("value", True, None), "high": ("value", True, None),
              "rate": ("value_rate", True, None), "n": ("count", True, None),
              "hold_high": ("time", False, 0.0), "hold_low": ("time", False, 0.0),
              "name": ("str", False, None), "history_only": ("bool", False, False)},
    "pressure_step": {"to": ("pressure", True, None), "name": ("str", False, None),
                      "history_only": ("bool", False, False)},
    "pressure_hold": {"duration": ("time", True, None), "name": ("str", False, None),
                      "history_only": ("bool", False, False)},
    "sine": {"amplitude": ("pressure", True, None), "frequency": ("frequency", True, None),
             "cycles": ("count", True, None), "offset": ("pressure", False, 0.0),
             "history_cycles": ("count", False, 0), "name": ("str", False, None)},
    "repeat": {"n": ("count", True, None), "wait": ("time", False, 0.0),
               "name": ("str", False, None), "segment": ("children", True, None)},
}

_CONSTRUCTORS: dict[str, Callable[..., Segment]] = {
    "ramp": ramp, "hold": hold, "cycle": cycle, "pressure_step": pressure_step,
    "pressure_hold": pressure_hold, "sine": sine,
    "repeat": lambda segment, n, wait=0.0, name=None: repeat(segment, n, wait, name),
}


def segment_from_dict(d: Any, key: str = "segment[0]",
                      convert: Callable[[str, Any, str], Any] | None = None) -> Segment:
    """Build a segment from its dict form (``{"type": "ramp", "to": 0.03, ...}``).

    Args:
        d: the dict; a repeat's children are under ``"segment"``.
        key: its location for error messages (``"segment[2]"``).
        convert: ``convert(kind, raw, key) -> value`` turning a raw value into SI (protocol
            files parse units here); default: values are already SI.
    Raises: ProtocolError with ``key`` = ``"<key>.<param>"`` for unknown, missing or bad keys.
    """
    if not isinstance(d, dict):
        raise ProtocolError(f"must be a table of segment keys, got {d!r}", key=key)
    kind = d.get("type")
    if kind is None:
        raise ProtocolError(f"missing key 'type' (one of: {', '.join(SEGMENT_FIELDS)})",
                            key=key, param="type")
    if kind not in SEGMENT_FIELDS:
        raise ProtocolError(f"unknown segment type {kind!r} (valid: "
                            f"{', '.join(SEGMENT_FIELDS)})", key=f"{key}.type", param="type")
    fields = SEGMENT_FIELDS[kind]
    for k in d:
        if k != "type" and k not in fields:
            raise ProtocolError(f"unknown key {k!r} for a {kind} segment (valid: "
                                f"{', '.join(['type', *fields])})", key=f"{key}.{k}", param=k)
    missing = [k for k, (_, req, _) in fields.items() if req and k not in d]
    if missing:
        need = ", ".join(k for k, (_, req, _) in fields.items() if req)
        raise ProtocolError(f"missing key {missing[0]!r} (a {kind} segment needs: {need})",
                            key=key, param=missing[0])
    kwargs: dict[str, Any] = {}
    for k, (fkind, _, _) in fields.items():
        if k not in d:
            continue
        raw = d[k]
        if fkind == "children":
            if not isinstance(raw, list) or not raw:
                raise ProtocolError("must be a non-empty list of segment tables",
                                    key=f"{key}.{k}", param=k)
            kwargs[k] = [segment_from_dict(child, f"{key}.segment[{j}]", convert)
                         for j, child in enumerate(raw)]
        elif convert is not None:
            kwargs[k] = convert(fkind, raw, f"{key}.{k}")
        else:
            kwargs[k] = raw
    try:
        return _CONSTRUCTORS[kind](**kwargs)
    except ProtocolError as exc:
        if exc.param is None or (exc.key or "").startswith(key):
            raise
        raise exc.located(key=f"{key}.{exc.param}") from None


def protocol_from_dict(d: dict, convert: Callable[[str, Any, str], Any] | None = None
                       ) -> Protocol:
    """Rebuild a protocol from :meth:`Protocol.to_dict` output (e.g. a run's metadata)."""
    if not isinstance(d, dict):
        raise ProtocolError(f"expected a protocol dict, got {type(d).__name__}")
    segs = [segment_from_dict(s, f"segment[{i}]", convert)
            for i, s in enumerate(d.get("segments") or [])]
    contact = d.get("contact")
    if contact is not None:
        unknown = set(contact) - set(CONTACT_FIELDS)
        if unknown:
            raise ProtocolError(f"unknown key(s) {sorted(unknown)} (valid: "
                                f"{', '.join(CONTACT_FIELDS)})", key="contact")
        contact = ContactSearch(**contact)
    params = {k: (tuple(v) if isinstance(v, list) else v)
              for k, v in (d.get("params") or {}).items()}
    return Protocol(name=d.get("name", ""), title=d.get("title") or d.get("name", ""),
                    control=d.get("control", ""), height=d.get("height"), segments=tuple(segs),
                    params=params, frame_rate=d.get("frame_rate"), origin=d.get("origin"),
                    contact=contact)


