"""The PI C-863 Mercury controller with an M-451 stage as a state machine without any I/O,
written from the controller's documented behaviour (PI manual MS249E, chapter 8 "GCS
Commands", and ``HARDWARE.md``) as an independent witness for GCS clients.

It shares no code with any client (no import from ``drivers``): its own line framing, number
grammar, error table and parameter table. Units on the wire are mm, mm/s, mm/s² and s.

Framing: LF-terminated lines (cp1252); mnemonics are not case-sensitive (MS249E p. 115:
``pos? 1`` is ``POS? 1``). The single-character commands ``#4`` ``#5`` ``#7`` ``#8``
``#24`` (bytes 0x04 0x05 0x07 0x08 0x18; pp. 126-128) are picked out wherever they appear;
any other control byte (e.g. 0x06, ``#6``, which the C-863 does not have) is ignored without
touching the line around it (TAB and CR stay part of the line). A line that never gets its
LF latches error 307, an over-long line error 3. Daisy-chain addressing: ``"1 POS? 1"`` /
``"1 0 POS? 1"``; a line for another device is ignored; the reply to an addressed line starts
``"<sender> <own> "``. Multi-line replies end every line but the last with space + LF.

What the C-863.12 answers besides motion (MS249E chapter 8): command levels (``CCL`` with
the password of level 1, ``CCL?``; p. 133): parameters of level 1 (``HPA?`` gives each
one's level) need ``CCL 1`` for ``SPA``/``SEP``; volatile and non-volatile parameters
(``SPA``/``SPA?`` the working values, ``SEP``/``SEP?`` the non-volatile memory with its
password, ``WPA`` saves the working values there, ``RPA`` loads them back, power-on and
``RBT`` load them); the data recorder (:mod:`sim_hardware.c863_recorder`: ``DRC``,
``DRC?``, ``DRT``, ``DRT?``, ``RTR``, ``RTR?``, ``TNR?``, ``DRL?``, ``DRR?`` with the GCS
array header, ``HDR?``, ``STE``; pp. 145-157 and 185), ``TCV?``. Commands the C-863 does not
have (e.g. ``CLR``) are unknown (error 2). Not emulated: macros (``MAC``, ``VAR``, ... ;
``#8`` reports that none runs), joystick, trigger output and analog input commands.

Motion: the profile generator (:mod:`sim_hardware.trapezoid`) and, with a
``servo_bandwidth``, the servo's following error (:mod:`sim_hardware.servo_loop`); ``POS?``
and the recorder's current position are the stage's, the commanded position the profile's.

Errors (set on failure; a query that fails gives no reply; ``ERR?`` reads and clears; a new
error overwrites an unread one, as the manual's "last error" says): unknown command → 2 (no
reply, the line stays in sync); bad axis → 15; too many parameters → 24; missing parameter →
26; bad number → 25; bad integer/flag → 1, flag not 0/1 → 17; move while unreferenced, with
servo off or while referencing → 5; target outside ``TMN?``..``TMX?`` → 7; velocity outside
(0, ``SPA 0xA``] → 8; ``STP``/``HLT``/``#24`` → 10; unknown parameter → 54; wrong password
→ 56; no such record table → 57, record option → 58, record source → 59; a level-1
parameter below ``CCL 1`` → 60; fewer points recorded than asked → 77, a table that records
nothing → 78; driving into a limit switch → 216 (the motion stops at the switch, the servo
stays on); :meth:`C863Model.inject_motion_error` → 1024 (servo off, axis stays referenced).
Choices the documents leave open are marked *unconfirmed* where they are made.

Time: motion uses any clock object with ``now() -> float`` (s); with a virtual clock,
positions follow the clock, so time advances when the client sleeps on the same clock.
Wire-level timing (307, reboot) is wall time, passed in by the caller.
"""
from __future__ import annotations

import collections
import math
import re
import threading
import time
from dataclasses import dataclass
from typing import Callable, Protocol

from .c863_recorder import (
    POINTS,
    RECORD_OPTIONS,
    TABLES,
    TRIGGER_DEFAULT,
    TRIGGER_NEXT_COMMAND,
    TRIGGER_OPTIONS,
    TRIGGER_POSITION_COMMAND,
    DataRecorder,
)
from .servo_loop import ErrorState, ServoSpan, next_start
from .trapezoid import MovePlan, plan_brake, plan_move


class ClockLike(Protocol):
    """What the model needs of a clock: the current time in s."""

    def now(self) -> float: ...


class WallClock:
    """Wall time (``time.monotonic``), the default motion clock."""

    def now(self) -> float:
        return time.monotonic()


# ------------------------------------------------------------------------------ error table
#: The controller error codes this model can set, with their GCS symbols (MS249E 8.7).
ERROR_NAMES: dict[int, str] = {
    0: "PI_CNTR_NO_ERROR", 1: "PI_CNTR_PARAM_SYNTAX", 2: "PI_CNTR_UNKNOWN_COMMAND",
    3: "PI_CNTR_COMMAND_TOO_LONG", 5: "PI_CNTR_MOVE_WITHOUT_REF_OR_NO_SERVO",
    7: "PI_CNTR_POS_OUT_OF_LIMITS", 8: "PI_CNTR_VEL_OUT_OF_LIMITS", 10: "PI_CNTR_STOP",
    15: "PI_CNTR_INVALID_AXIS_IDENTIFIER", 17: "PI_CNTR_PARAM_OUT_OF_RANGE",
    24: "PI_CNTR_PARAM_NR", 25: "PI_CNTR_INVALID_REAL_NR", 26: "PI_CNTR_MISSING_PARAM",
    54: "PI_CNTR_UNKNOWN_PARAMETER", 56: "PI_CNTR_INVALID_PASSWORD",
    57: "PI_CNTR_INVALID_RECORDER_CHAN", 58: "PI_CNTR_INVALID_RECORDER_SRC_OPT",
    59: "PI_CNTR_INVALID_RECORDER_SRC_CHAN", 60: "PI_CNTR_PARAM_PROTECTION",
    77: "PI_CNTR_NOT_ENOUGH_RECORDED_DATA", 78: "PI_CNTR_TABLE_DEACTIVATED",
    216: "PI_CNTR_ON_LIMIT_SWITCH", 307: "PI_CNTR_RECEIVING_TIMEOUT",
    1024: "PI_CNTR_MOTION_ERROR",
}
E_OK, E_SYNTAX, E_UNKNOWN, E_TOO_LONG = 0, 1, 2, 3
E_NOT_ALLOWED, E_POS_LIMIT, E_VEL_LIMIT, E_STOPPED = 5, 7, 8, 10
E_AXIS, E_RANGE, E_NPARAMS, E_FLOAT, E_MISSING = 15, 17, 24, 25, 26
E_PARAM, E_PROTECTED, E_LIMIT_SWITCH, E_TIMEOUT, E_MOTION = 54, 60, 216, 307, 1024
E_PASSWORD, E_RECORD_TABLE, E_RECORD_OPTION, E_RECORD_SOURCE = 56, 57, 58, 59
E_NOT_RECORDED, E_TABLE_OFF = 77, 78

# ------------------------------------------------------------------------------ grammar
#: a GCS number: optional sign, digits with optional decimals (zero padding allowed),
#: optional exponent (exponents accepted: *unconfirmed*)
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?", re.ASCII)
_INTEGER = re.compile(r"[+-]?\d+", re.ASCII)
_ADDRESS = re.compile(r"\d{1,3}", re.ASCII)

CTRL_STATUS, CTRL_MOTION, CTRL_READY, CTRL_MACRO, CTRL_STOP = 0x04, 0x05, 0x07, 0x08, 0x18
#: the single-character commands of MS249E (#4 p. 126, #5, #7, #8 p. 127, #24)
CONTROL_BYTES = frozenset({CTRL_STATUS, CTRL_MOTION, CTRL_READY, CTRL_MACRO, CTRL_STOP})
#: control characters that belong to a command line: TAB, CR (then part of the line's last
#: word: ``POS? 1\r`` names axis ``1\r``) and the terminating LF; any other control byte
#: is ignored without touching the line (*unconfirmed*)
_LINE_CONTROLS = frozenset({0x09, 0x0A, 0x0D})
READY, BUSY = 0xB1, 0xB0

MIN_VELOCITY = 1e-6          # mm/s; slower VEL → error 8 (keeps motion times finite)
MAX_VELOCITY_PARAM = 1000.0  # mm/s; largest SPA 0xA accepted
MIN_ACCELERATION = 1e-3      # mm/s²
MAX_POSITION_SET = 1e6       # mm; largest |POS| accepted
MOTOR_TIME_CONSTANT = 0.01   # s: the control-value model's motor (see control_value)
MOTOR_SPEED_MARGIN = 1.5     # no-load speed at full output / maximum velocity


class _GCSError(Exception):
    def __init__(self, code: int):
        super().__init__(code)
        self.code = code


# ------------------------------------------------------------------------------ parameters
Value = float | int | str


class _Param:
    """One parameter: ID, ``HPA?`` type/group/text, the command level ``SPA``/``SEP`` need
    (``CCL``), ``get(model)``, ``parse(model, token) -> value`` (raises the GCS error of a
    bad value) and ``apply(model, value, t)``."""

    __slots__ = ("pid", "kind", "group", "text", "level", "get", "parse", "apply")

    def __init__(self, pid: int, kind: str, group: str, text: str, level: int,
                 get: Callable[["C863Model"], Value],
                 parse: Callable[["C863Model", str], Value],
                 apply: Callable[["C863Model", Value, float], None]) -> None:
        self.pid, self.kind, self.group, self.text, self.level = pid, kind, group, text, level
        self.get, self.parse, self.apply = get, parse, apply


def _float_in(lo: float, hi: float, code: int = 17) -> Callable[["C863Model", str], Value]:
    def parse(m: "C863Model", tok: str) -> Value:
        x = m.number(tok)
        if not lo <= x <= hi:
            raise _GCSError(code)
        return x
    return parse


def _any_float(m: "C863Model", tok: str) -> Value:
    return m.number(tok)


def _int_in(lo: int, hi: int) -> Callable[["C863Model", str], Value]:
    def parse(m: "C863Model", tok: str) -> Value:
        if not _INTEGER.fullmatch(tok):
            raise _GCSError(E_SYNTAX)
        v = int(tok)
        if not lo <= v <= hi:
            raise _GCSError(E_RANGE)
        return v
    return parse


def _text(m: "C863Model", tok: str) -> Value:
    return tok


def _attr(name: str) -> Callable[["C863Model", Value, float], None]:
    def apply(m: "C863Model", value: Value, t: float) -> None:
        setattr(m, name, value)
    return apply


def _param(pid: int, kind: str, group: str, text: str, attr: str,
           parse: Callable[["C863Model", str], Value], level: int = 0,
           apply: Callable[["C863Model", Value, float], None] | None = None) -> _Param:
    """A parameter stored in the model attribute ``attr``."""
    return _Param(pid, kind, group, text, level, lambda m: getattr(m, attr), parse,
                  apply if apply is not None else _attr(attr))


def _apply_max_velocity(m: "C863Model", v: Value, t: float) -> None:
    m.max_velocity = float(v)
    if m.velocity > m.max_velocity:
        m.set_velocity(m.max_velocity, t)


def _parse_velocity(m: "C863Model", tok: str) -> Value:
    v = m.number(tok)
    if not MIN_VELOCITY <= v <= m.max_velocity:
        raise _GCSError(E_VEL_LIMIT)
    return v


def _parse_accel(limit: str) -> Callable[["C863Model", str], Value]:
    def parse(m: "C863Model", tok: str) -> Value:
        a = m.number(tok)
        if not MIN_ACCELERATION <= a <= getattr(m, limit):
            raise _GCSError(E_RANGE)
        return a
    return parse


def _apply_accel(attr: str) -> Callable[["C863Model", Value, float], None]:
    def apply(m: "C863Model", a: Value, t: float) -> None:
        m.set_accel(attr, float(a), t)
    return apply


def _travel_end(index: int) -> Callable[["C863Model", Value, float], None]:
    def apply(m: "C863Model", x: Value, t: float) -> None:
        ends = list(m.travel)
        ends[index] = float(x)
        if not ends[0] < ends[1]:
            raise _GCSError(E_RANGE)
        m.travel = (ends[0], ends[1])
    return apply


def _switch_distance(index: int) -> Callable[["C863Model", Value, float], None]:
    def apply(m: "C863Model", d: Value, t: float) -> None:
        sw = list(m.switches)
        sw[index] = m.reference_position + (float(d) if index else -float(d))
        m.switches = (sw[0], sw[1])
    return apply


def _apply_reference_position(m: "C863Model", x: Value, t: float) -> None:
    # the switches stay where they are physically: their distances to the reference change
    m.reference_position = float(x)


_FLAG = _int_in(0, 1)
_LEVEL_1 = 1   # the command level (CCL) that protected parameters need

#: The parameters ``HPA?`` lists and ``SPA?``/``SEP?`` answer, with MS249E's IDs (the
#: subset, the texts and which are protected — level 1, ``CCL 1`` first — are
#: *unconfirmed*). ``HPA?`` gives the level in its first field. Stored-only parameters are
#: kept and reported but change nothing in the emulated motion: 0xE/0xF (the emulator keeps
#: its positions in mm), 0x13, 0x18, 0x1A, 0x31. The order is the order in which the
#: non-volatile values are applied at power-on (limits before the values they bound).
PARAMETERS: dict[int, _Param] = {p.pid: p for p in (
    _param(0x1, "INT", "Servo", "P term", "p_term", _int_in(0, 32767)),
    _param(0x2, "INT", "Servo", "I term", "i_term", _int_in(0, 32767)),
    _param(0x3, "INT", "Servo", "D term", "d_term", _int_in(0, 32767)),
    _param(0x4, "INT", "Servo", "I-limit", "i_limit", _int_in(0, 32767)),
    _param(0x8, "FLOAT", "Servo", "Maximum position error (phys. unit)",
           "max_position_error", _float_in(1e-6, 1e3)),
    _param(0x9, "INT", "Servo", "Maximum motor output", "max_motor_output",
           _int_in(0, 32767), _LEVEL_1),
    _param(0x4A, "FLOAT", "Motion", "Maximum closed-loop acceleration (phys. unit/s2)",
           "max_acceleration", _float_in(MIN_ACCELERATION, 1e6), _LEVEL_1),
    _param(0x4B, "FLOAT", "Motion", "Maximum closed-loop deceleration (phys. unit/s2)",
           "max_deceleration", _float_in(MIN_ACCELERATION, 1e6), _LEVEL_1),
    _param(0xA, "FLOAT", "Motion", "Maximum closed-loop velocity (phys. unit/s)",
           "max_velocity", _float_in(MIN_VELOCITY, MAX_VELOCITY_PARAM), 0,
           _apply_max_velocity),
    _param(0xB, "FLOAT", "Motion", "Closed-loop acceleration (phys. unit/s2)", "acc",
           _parse_accel("max_acceleration"), 0, _apply_accel("acc")),
    _param(0xC, "FLOAT", "Motion", "Closed-loop deceleration (phys. unit/s2)", "dec",
           _parse_accel("max_deceleration"), 0, _apply_accel("dec")),
    _param(0xE, "INT", "Stage", "Numerator of the counts-per-physical-unit factor",
           "counts_numerator", _int_in(1, 2**31 - 1), _LEVEL_1),
    _param(0xF, "INT", "Stage", "Denominator of the counts-per-physical-unit factor",
           "counts_denominator", _int_in(1, 2**31 - 1), _LEVEL_1),
    _param(0x13, "INT", "Stage", "Is rotary stage (0 = linear, 1 = rotary)", "rotary",
           _FLAG, _LEVEL_1),
    _param(0x14, "INT", "Stage", "Has reference switch (0 = no, 1 = yes)",
           "has_reference_switch", _FLAG, _LEVEL_1),
    _param(0x15, "FLOAT", "Stage", "Maximum travel in positive direction (phys. unit)",
           "travel_max", _any_float, _LEVEL_1, _travel_end(1)),
    _param(0x16, "FLOAT", "Stage", "Value at reference position (phys. unit)",
           "reference_position", _any_float, _LEVEL_1, _apply_reference_position),
    _Param(0x17, "FLOAT", "Stage", "Distance from reference to negative limit (phys. unit)",
           _LEVEL_1, lambda m: m.reference_position - m.switches[0], _float_in(0.0, 1e6),
           _switch_distance(0)),
    _param(0x18, "INT", "Stage", "Limit switches active low (0 = high, 1 = low)",
           "limit_switches_active_low", _FLAG, _LEVEL_1),
    _param(0x1A, "INT", "Stage", "Has brake (0 = no, 1 = yes)", "has_brake", _FLAG,
           _LEVEL_1),
    _Param(0x2F, "FLOAT", "Stage", "Distance from reference to positive limit (phys. unit)",
           _LEVEL_1, lambda m: m.switches[1] - m.reference_position, _float_in(0.0, 1e6),
           _switch_distance(1)),
    _param(0x30, "FLOAT", "Stage", "Maximum travel in negative direction (phys. unit)",
           "travel_min", _any_float, _LEVEL_1, _travel_end(0)),
    _param(0x31, "INT", "Stage", "Invert reference signal (0 = no, 1 = yes)",
           "invert_reference", _FLAG, _LEVEL_1),
    _param(0x32, "INT", "Stage", "Has no limit switches (0 = has limit switches)",
           "has_no_limit_switches", _FLAG, _LEVEL_1),
    _param(0x36, "FLOAT", "Motion", "Settling window (phys. unit)", "settle_window",
           _float_in(0.0, 1e3)),
    _param(0x3C, "CHAR", "Stage", "Stage name", "stage_name", _text, _LEVEL_1),
    _param(0x3F, "FLOAT", "Motion", "Settling time (s)", "settle_time", _float_in(0.0, 1e3)),
    _param(0x49, "FLOAT", "Motion", "Closed-loop velocity (phys. unit/s)", "velocity",
           _parse_velocity, 0, lambda m, v, t: m.set_velocity(float(v), t)),
    _param(0x50, "FLOAT", "Motion", "Velocity for reference moves (phys. unit/s)",
           "reference_velocity", _float_in(MIN_VELOCITY, MAX_VELOCITY_PARAM)),
)}

#: ``CCL`` password of command level 1 (MS249E, CCL; compared without case: *unconfirmed*)
CCL_PASSWORD = "ADVANCED"
#: password of ``SEP`` and ``WPA`` (MS249E; PIPython's default for both)
NV_PASSWORD = "100"

DEFAULT_SERIAL = "0123456789"
DEFAULT_FIRMWARE = "01.100"

#: ``HLP?``: every command the model knows, with a short description (MS249E's command
#: names; the wording of the HLP? lines is *unconfirmed*)
COMMAND_HELP = (
    ("#4", "Request Status Register"), ("#5", "Request Motion Status"),
    ("#7", "Request Controller Ready Status"), ("#8", "Query If Macro Is Running"),
    ("#24", "Stop All Axes"), ("*IDN?", "Get Device Identification"),
    ("ACC", "Set Closed-Loop Acceleration"), ("ACC?", "Get Closed-Loop Acceleration"),
    ("CCL", "Set Command Level"), ("CCL?", "Get Command Level"),
    ("CST", "Set Assignment Of Stages To Axes"), ("CST?", "Get Assignment Of Stages To Axes"),
    ("CSV?", "Get Current Syntax Version"), ("DEC", "Set Closed-Loop Deceleration"),
    ("DEC?", "Get Closed-Loop Deceleration"), ("DIO", "Set Digital Output Lines"),
    ("DIO?", "Get Digital Input Lines"), ("DRC", "Set Data Recorder Configuration"),
    ("DRC?", "Get Data Recorder Configuration"), ("DRL?", "Get Number Of Recorded Points"),
    ("DRR?", "Get Recorded Data Values"), ("DRT", "Set Data Recorder Trigger Source"),
    ("DRT?", "Get Data Recorder Trigger Source"), ("ERR?", "Get Error Number"),
    ("FNL", "Fast Reference Move To Negative Limit"),
    ("FPL", "Fast Reference Move To Positive Limit"),
    ("FRF", "Fast Reference Move To Reference Switch"), ("FRF?", "Get Referencing Result"),
    ("HDR?", "Get All Data Recorder Options"), ("HLP?", "Get List Of Available Commands"),
    ("HLT", "Halt Motion Smoothly"), ("HPA?", "Get List Of Available Parameters"),
    ("LIM?", "Indicate Limit Switches"), ("MOV", "Set Target Position"),
    ("MOV?", "Get Target Position"), ("MVR", "Set Target Relative To Current Position"),
    ("ONT?", "Get On-Target State"), ("POS", "Set Real Position"),
    ("POS?", "Get Real Position"), ("RBT", "Reboot System"),
    ("RON", "Set Reference Mode"), ("RON?", "Get Reference Mode"),
    ("RPA", "Reset Volatile Memory Parameters"), ("RTR", "Set Record Table Rate"),
    ("RTR?", "Get Record Table Rate"), ("SAI?", "Get List Of Current Axis Identifiers"),
    ("SEP", "Set Non-Volatile Memory Parameters"),
    ("SEP?", "Get Non-Volatile Memory Parameters"),
    ("SPA", "Set Volatile Memory Parameters"), ("SPA?", "Get Volatile Memory Parameters"),
    ("SRG?", "Query Status Register Value"),
    ("STE", "Start Step And Response Measurement"), ("STP", "Stop All Axes"),
    ("SVO", "Set Servo Mode"), ("SVO?", "Get Servo Mode"),
    ("TCV?", "Get Commanded Closed-Loop Velocity"), ("TIO?", "Tell Digital I/O Lines"),
    ("TMN?", "Get Minimum Commandable Position"),
    ("TMX?", "Get Maximum Commandable Position"), ("TNR?", "Get Number Of Record Tables"),
    ("TRS?", "Indicate Reference Switch"), ("VEL", "Set Closed-Loop Velocity"),
    ("VEL?", "Get Closed-Loop Velocity"), ("VER?", "Get Versions Of Firmware And Drivers"),
    ("WPA", "Save Parameters To Non-Volatile Memory"),
)


@dataclass(frozen=True)
class _PowerOn:
    """The state the controller starts in (and returns to after ``RBT``)."""

    max_velocity: float
    velocity: float
    acceleration: float
    deceleration: float
    initial_position: float
    reference_position: float
    reference_velocity: float
    servo: bool
    referenced: bool
    stage_name: str
    settle_time: float


class C863Model:
    """The C-863 + M-451 controller state machine, without any I/O (thread-safe).

    Args (mm, mm/s, mm/s², s):
        clock: motion time source with ``now()`` (default: wall time).
        travel: soft travel limits (``TMN?``, ``TMX?``).
        limit_switches: positions of the negative and positive limit switches (default: the
            ends of ``travel``); a move that reaches one stops there with error 216.
        max_velocity: parameter 0xA. velocity: initial ``VEL`` (default max/2).
        acceleration, deceleration: ``ACC``/``DEC`` (deceleration defaults to acceleration).
        max_acceleration: largest ``ACC``/``DEC`` accepted (parameters 0x4A, 0x4B).
        resolution: position quantisation of ``POS?`` and the default settling window.
        address: daisy-chain device number 1–16.
        initial_position: physical position at power-on (default 20 % of the travel).
        reference_position: reference switch (default mid travel).
        reference_velocity: speed of FRF/FNL/FPL (parameter 0x50; default min(vmax, 5)).
        servo, referenced: power-on state (default off / not referenced).
        line_timeout: s (wall) after which a line without LF latches error 307.
        settle_time: s after motion end before ``ONT?`` reports 1 (parameter 0x3F).
        nul_prefix: start multi-line replies with ``\\x00`` as some real units do.
        reboot_time: s (wall) during which input is ignored after ``RBT``.
        serial_number, firmware: fields 3 and 4 of ``*IDN?``; idn: the whole reply instead.
        stage_name: ``CST?`` and parameter 0x3C. max_line: longest accepted line (bytes).
        servo_bandwidth: closed-loop bandwidth in Hz of the following-error model
            (:mod:`sim_hardware.servo_loop`), or None for a stage that follows the profile
            exactly (the default).
    The constructor's values are the factory settings: the non-volatile parameters at the
    first power-on (``SEP``/``WPA`` change them, ``RBT``/``RPA`` load them).
    Raises ValueError for inconsistent settings. Positions: the physical frame equals the
    controller frame once referenced; before referencing ``POS?`` counts from 0 at power-on.
    """

    travel: tuple[float, float]
    switches: tuple[float, float]
    counts_numerator: int
    counts_denominator: int
    max_deceleration: float
    max_motor_output: int
    max_acceleration: float
    max_velocity: float
    velocity: float
    acc: float
    dec: float
    reference_position: float
    reference_velocity: float
    stage_name: str
    settle_time: float
    settle_window: float
    servo: bool
    referenced: bool
    p_term: int
    i_term: int
    d_term: int
    i_limit: int
    max_position_error: float

    def __init__(self, clock: ClockLike | None = None, *,
                 travel: tuple[float, float] = (0.0, 50.0),
                 limit_switches: tuple[float, float] | None = None,
                 max_velocity: float = 10.0, velocity: float | None = None,
                 acceleration: float = 20.0, deceleration: float | None = None,
                 max_acceleration: float = 1000.0, resolution: float = 1e-4, address: int = 1,
                 initial_position: float | None = None,
                 reference_position: float | None = None,
                 reference_velocity: float | None = None, servo: bool = False,
                 referenced: bool = False, line_timeout: float = 0.5,
                 settle_time: float = 0.0, nul_prefix: bool = False, reboot_time: float = 0.5,
                 serial_number: str = DEFAULT_SERIAL, firmware: str = DEFAULT_FIRMWARE,
                 idn: str | None = None, stage_name: str = "M-451.1DG",
                 max_line: int = 256, servo_bandwidth: float | None = None) -> None:
        lo, hi = (float(travel[0]), float(travel[1]))
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"travel must be (min, max) with min < max, got {travel!r}")
        sw = (lo, hi) if limit_switches is None else (float(limit_switches[0]),
                                                      float(limit_switches[1]))
        if not (math.isfinite(sw[0]) and math.isfinite(sw[1]) and sw[0] < sw[1]):
            raise ValueError(f"limit_switches must be (negative, positive), got {sw!r}")
        for nm, val in (("max_velocity", max_velocity), ("acceleration", acceleration),
                        ("resolution", resolution), ("line_timeout", line_timeout)):
            if not (math.isfinite(val) and val > 0):
                raise ValueError(f"{nm} must be > 0, got {val!r}")
        if not (isinstance(address, int) and 1 <= address <= 16):
            raise ValueError(f"address must be 1..16, got {address!r}")
        if servo_bandwidth is not None and not (math.isfinite(servo_bandwidth)
                                                and servo_bandwidth > 0):
            raise ValueError(f"servo_bandwidth must be > 0 Hz or None, got {servo_bandwidth!r}")
        self.servo_bandwidth = None if servo_bandwidth is None else float(servo_bandwidth)
        self.clock: ClockLike = clock if clock is not None else WallClock()
        self.travel = (lo, hi)
        self.switches = sw
        self.resolution = float(resolution)
        self.address = address
        self.line_timeout = float(line_timeout)
        self.nul_prefix = bool(nul_prefix)
        self.reboot_time = float(reboot_time)
        self.serial_number = serial_number
        self.firmware = firmware
        self.idn = idn if idn is not None else (
            f"(c)2024 Physik Instrumente (PI) GmbH & Co. KG, C-863.11, {serial_number}, "
            f"{firmware}")
        self.max_line = int(max_line)
        self.max_acceleration = self.max_deceleration = float(max_acceleration)
        self._decimals = max(0, min(9, int(math.ceil(-math.log10(self.resolution) - 1e-9))))
        self._power_on = _PowerOn(
            max_velocity=float(max_velocity),
            velocity=float(velocity) if velocity is not None else float(max_velocity) / 2,
            acceleration=float(acceleration),
            deceleration=float(deceleration) if deceleration is not None else float(acceleration),
            initial_position=(float(initial_position) if initial_position is not None
                              else lo + 0.2 * (hi - lo)),
            reference_position=(float(reference_position) if reference_position is not None
                                else 0.5 * (lo + hi)),
            reference_velocity=(float(reference_velocity) if reference_velocity is not None
                                else min(float(max_velocity), 5.0)),
            servo=bool(servo), referenced=bool(referenced), stage_name=stage_name,
            settle_time=float(settle_time))
        p = self._power_on
        if not (sw[0] <= p.initial_position <= sw[1] and lo <= p.reference_position <= hi):
            raise ValueError("initial_position must lie between the limit switches and "
                             "reference_position within travel")
        if not 0 < p.velocity <= p.max_velocity <= MAX_VELOCITY_PARAM \
                or p.reference_velocity <= 0:
            raise ValueError(f"need 0 < velocity <= max_velocity <= {MAX_VELOCITY_PARAM} and "
                             f"reference_velocity > 0")
        for nm, val in (("acceleration", p.acceleration), ("deceleration", p.deceleration)):
            if not MIN_ACCELERATION <= val <= self.max_acceleration:
                raise ValueError(f"{nm} must be in [{MIN_ACCELERATION}, max_acceleration]")
        self._lock = threading.RLock()
        self._spans: collections.deque[ServoSpan] = collections.deque(maxlen=512)
        #: faults that happen at a clock time (schedule_fault), in time order
        self._scheduled: list[tuple[float, str]] = []
        self._factory_settings()
        #: the non-volatile parameter memory (pid → value), loaded at power-on
        self._eeprom: dict[int, Value] = {pid: par.get(self) for pid, par in
                                          PARAMETERS.items()}
        self._power_up(self.clock.now())
        # framing state (wall time)
        self._buf = bytearray()
        self._overflow = False
        self._last_rx = 0.0
        self._deaf_until = 0.0

    # ------------------------------------------------------------ state
    def _factory_settings(self) -> None:
        """The parameters' factory values (what the non-volatile memory starts with)."""
        p = self._power_on
        self.max_velocity = p.max_velocity
        self.velocity = p.velocity
        self.acc = p.acceleration
        self.dec = p.deceleration
        self.reference_position = p.reference_position
        self.reference_velocity = p.reference_velocity
        self.stage_name = p.stage_name
        self.settle_time = p.settle_time
        self.settle_window = self.resolution
        self.p_term, self.i_term, self.d_term, self.i_limit = 40, 60, 120, 2000
        self.max_position_error = 1.0
        self.max_motor_output = 32767
        self.counts_numerator = max(1, int(round(1.0 / self.resolution)))
        self.counts_denominator = 1
        self.rotary = self.limit_switches_active_low = self.has_brake = 0
        self.invert_reference = self.has_no_limit_switches = 0
        self.has_reference_switch = 1

    @property
    def travel_min(self) -> float:
        """``TMN?`` (parameter 0x30), mm."""
        return self.travel[0]

    @property
    def travel_max(self) -> float:
        """``TMX?`` (parameter 0x15), mm."""
        return self.travel[1]

    def _power_up(self, t: float) -> None:
        """Power-on (and ``RBT``): the volatile state from scratch, the parameters from the
        non-volatile memory, the data recorder at its defaults (volatile, MS249E p. 75),
        command level 0."""
        p = self._power_on
        self.servo = p.servo
        self.referenced = p.referenced
        self.ron = True
        self.referencing: str | None = None
        self.ccl = 0
        self.recorder = DataRecorder()
        x = self.physical_position(t) if self._spans else p.initial_position
        self._set_traj(MovePlan.still(t, x), rest=True)
        # counter = physical + offset; counts from 0 at power-on until referenced
        self.offset = 0.0 if self.referenced else -x
        self.target = x + self.offset
        self.error = E_OK
        self.dio = 0
        self._into_switch = False
        for param in PARAMETERS.values():
            try:
                param.apply(self, self._eeprom[param.pid], t)
            except _GCSError:   # a value the memory holds but the state refuses: keep it
                pass

    def _set_traj(self, traj: MovePlan, *, rest: bool = False) -> None:
        """The profile generator follows ``traj`` from its start; the servo's error carries
        on from the last trajectory (``rest``: the stage is at rest at the trajectory's
        start, e.g. with the servo off)."""
        start = ErrorState() if rest or not self._spans else next_start(
            self._spans[-1], traj.t_start, traj)
        span = ServoSpan(traj, start, self.servo_bandwidth)
        self._traj = traj
        self._span = span
        self._spans.append(span)

    def _update(self, t: float) -> None:
        """Apply events due by time t (faults scheduled by then, at their own times; end of a
        reference move, arrival at a limit switch) and record the data recorder's points due
        by then, each with the state it was taken in."""
        while self._scheduled and self._scheduled[0][0] <= t:
            at, kind = self._scheduled.pop(0)
            self._advance(at)
            if kind == "motion_error":
                self._release(at)
                self.error = E_MOTION
            else:
                self._stop_now(at)
                self.error = E_LIMIT_SWITCH
        self._advance(t)

    def schedule_fault(self, kind: str, at: float) -> None:
        """Let a fault happen at clock time ``at`` (s), whoever asks the controller then, as on
        the real controller during a move: ``"motion_error"`` (servo off, error 1024) or
        ``"limit_switch"`` (stop, error 216). ValueError for another kind."""
        if kind not in ("motion_error", "limit_switch"):
            raise ValueError(f"fault kind must be 'motion_error' or 'limit_switch', got "
                             f"{kind!r}")
        with self._lock:
            self._scheduled.append((float(at), kind))
            self._scheduled.sort()

    def _advance(self, t: float) -> None:
        """The events of the motion itself due by time t (see :meth:`_update`)."""
        moving = self._traj.moving(t)
        if not moving and (self.referencing is not None or self._into_switch):
            self.recorder.sample_until(self._traj.t_end, self._recorded_values)
        if not moving and self.referencing is not None:
            self.referencing = None
            self.referenced = True
            self.offset = 0.0
            self.target = self._traj.x_end
        if not moving and self._into_switch:
            self._into_switch = False
            self.target = self._traj.x_end + self.offset
            self.error = E_LIMIT_SWITCH
        self.recorder.sample_until(t, self._recorded_values)

    def _recorded_values(self, t: float) -> dict[int, float]:
        """What the data recorder records at clock time t (record option → value, mm, mm/s,
        mm/s²; the real position quantised like ``POS?``)."""
        r, v, a = self._span.commanded(t)
        x, vx, ax = self._span.actual(t)
        commanded = r + self.offset
        real = round((x + self.offset) / self.resolution) * self.resolution
        return {1: commanded, 2: real, 3: commanded - real, 70: v, 71: a, 72: vx,
                73: self.control_value(vx, ax)}

    def control_value(self, velocity: float, acceleration: float) -> float:
        """The motor drive (record option 73) the stage's motion needs: a DC motor whose
        no-load speed at full output (``max_motor_output``, parameter 0x9) is 1.5 × the
        maximum velocity and whose mechanical time constant is 10 ms; 0 with the servo off.
        The scale and the motor are the emulator's model (*unconfirmed*)."""
        if not self.servo:
            return 0.0
        return self.max_motor_output * (velocity + MOTOR_TIME_CONSTANT * acceleration) / (
            MOTOR_SPEED_MARGIN * self.max_velocity)

    def physical_position(self, t: float | None = None) -> float:
        """Physical stage position in mm at clock time t (default now), not quantised: the
        profile less the servo's following error.

        Exact for any t covered by the recent trajectory history (last 512 changes)."""
        with self._lock:
            now = self.clock.now()
            if self._scheduled:
                self._update(now)          # faults that happened by now changed the path
            t = now if t is None else t
            for span in reversed(self._spans):
                if span.traj.t_start <= t:
                    return span.actual(t)[0]
            first = self._spans[0]
            return first.traj.x_start - first.start.e

    def commanded_position(self, t: float | None = None) -> float:
        """The profile generator's position in mm (physical frame) at clock time t."""
        with self._lock:
            t = self.clock.now() if t is None else t
            for span in reversed(self._spans):
                if span.traj.t_start <= t:
                    return span.traj.state(t)[0]
            return self._spans[0].traj.x_start

    def _counter(self, t: float) -> float:
        return self._span.actual(t)[0] + self.offset

    def _fmt_pos(self, x: float) -> str:
        q = round(x / self.resolution) * self.resolution
        s = f"{q:.{self._decimals}f}"
        return s[1:] if s.startswith("-") and float(s) == 0.0 else s

    @staticmethod
    def _fmt(x: float) -> str:
        return f"{x:.6f}"

    def moving(self, t: float) -> bool:
        return self._traj.moving(t)

    def on_target(self, t: float) -> bool:
        return (self.servo and self.referencing is None and not self._traj.moving(t)
                and t >= self._traj.t_end + self.settle_time
                and abs(self._counter(t) - self.target) <= self.settle_window)

    def status_register(self, t: float) -> int:
        """``#4`` bits: 0 negative limit, 1 reference switch (on its positive side), 2 positive
        limit, 8 error, 12 servo on, 13 in motion, 14 referencing, 15 on target."""
        x = self._span.actual(t)[0]
        eps = 1e-9
        bits = 0
        bits |= 1 << 0 if x <= self.switches[0] + eps else 0
        bits |= 1 << 1 if x >= self.reference_position else 0
        bits |= 1 << 2 if x >= self.switches[1] - eps else 0
        bits |= 1 << 8 if self.error else 0
        bits |= 1 << 12 if self.servo else 0
        bits |= 1 << 13 if self._traj.moving(t) else 0
        bits |= 1 << 14 if self.referencing is not None else 0
        bits |= 1 << 15 if self.on_target(t) else 0
        return bits

    def _stop_now(self, t: float) -> None:
        """Abrupt stop: the profile stops where it is (the servo then settles there)."""
        x = self._traj.state(t)[0]
        self._set_traj(MovePlan.still(t, x))
        self.referencing = None
        self._into_switch = False
        self.target = x + self.offset

    def _release(self, t: float) -> None:
        """Servo off: the stage stays where it is, the profile with it."""
        x = self._span.actual(t)[0]
        self._set_traj(MovePlan.still(t, x), rest=True)
        self.referencing = None
        self._into_switch = False
        self.target = x + self.offset
        self.servo = False

    def _replan(self, t: float, counter_target: float, vmax: float) -> None:
        x, v = self._traj.state(t)
        phys = counter_target - self.offset
        lo, hi = self.switches
        self._into_switch = not lo <= phys <= hi
        phys = min(max(phys, lo), hi)
        self._set_traj(plan_move(t, x, v, phys, vmax, self.acc, self.dec))

    def inject_motion_error(self) -> None:
        """Servo switches off, motion stops, error 1024 (position error too large). The axis
        stays referenced (the encoder still counts)."""
        self.schedule_fault("motion_error", self.clock.now())
        with self._lock:
            self._update(self.clock.now())

    def inject_limit_switch(self) -> None:
        """The stage trips a limit switch now (e.g. a misplaced switch or soft limit): motion
        stops where it is, error 216, the servo stays on."""
        self.schedule_fault("limit_switch", self.clock.now())
        with self._lock:
            self._update(self.clock.now())

    # ------------------------------------------------------------ framing
    def feed(self, data: bytes, wall: float | None = None) -> list[bytes]:
        """Process received bytes; returns the replies (complete byte strings) in order.

        Never raises for any input: malformed lines set an error code instead."""
        wall = time.monotonic() if wall is None else wall
        out: list[bytes] = []
        with self._lock:
            for b in data:
                if wall < self._deaf_until:
                    continue
                if b in CONTROL_BYTES:
                    reply = self._control(b)
                    if reply is not None:
                        out.append(reply)
                elif b < 0x20 and b not in _LINE_CONTROLS:
                    continue  # a control byte the C-863 does not know (e.g. #6): ignored
                elif b == 0x0A:
                    line, overflow = bytes(self._buf), self._overflow
                    self._buf.clear()
                    self._overflow = False
                    if overflow:
                        self.error = E_TOO_LONG
                    else:
                        reply = self.execute_line(line.decode("cp1252", errors="replace"),
                                                  wall)
                        if reply is not None:
                            out.append(reply)
                elif len(self._buf) >= self.max_line:
                    self._overflow = True
                else:
                    self._buf.append(b)
            if data:
                self._last_rx = wall
        return out

    def poll(self, wall: float | None = None) -> None:
        """Latch error 307 if a partial line has waited longer than ``line_timeout``."""
        wall = time.monotonic() if wall is None else wall
        with self._lock:
            if (self._buf or self._overflow) and wall - self._last_rx > self.line_timeout:
                self._buf.clear()
                self._overflow = False
                self.error = E_TIMEOUT

    def partial_deadline(self) -> float | None:
        """Wall time at which the pending partial line times out, or None."""
        with self._lock:
            if self._buf or self._overflow:
                return self._last_rx + self.line_timeout
            return None

    def reset_framing(self) -> None:
        """Forget a partial line (the port was replugged)."""
        with self._lock:
            self._buf.clear()
            self._overflow = False

    def _control(self, b: int) -> bytes | None:
        t = self.clock.now()
        self._update(t)
        if b == CTRL_STATUS:
            return f"0x{self.status_register(t):X}\n".encode()
        if b == CTRL_MOTION:  # bit mask of moving axes (one axis: 0 or 1)
            return b"1\n" if self._traj.moving(t) else b"0\n"
        if b == CTRL_READY:
            return bytes((BUSY if self.referencing is not None else READY, 0x0A))
        if b == CTRL_MACRO:   # is a macro running? The emulator runs none
            return b"0\n"
        self._stop_now(t)  # #24
        self.error = E_STOPPED
        return None

    def execute_line(self, text: str, wall: float | None = None) -> bytes | None:
        """Execute one command line (without LF); returns the reply bytes or None."""
        tokens = [tok for tok in text.split(" ") if tok]
        prefix = ""
        if tokens and _ADDRESS.fullmatch(tokens[0]):
            target = int(tokens[0])
            sender = 0
            if len(tokens) > 1 and _ADDRESS.fullmatch(tokens[1]):
                sender = int(tokens[1])
                tokens = tokens[2:]
            else:
                tokens = tokens[1:]
            if target != self.address:
                return None
            prefix = f"{sender} {self.address} "
        if not tokens:
            return None
        with self._lock:
            t = self.clock.now()
            self._update(t)
            mnemonic, args = tokens[0].upper(), tokens[1:]   # not case-sensitive (p. 115)
            if self.recorder.trigger[0] == TRIGGER_NEXT_COMMAND:
                self.recorder.start(t)                   # "next command", then reset
                self.recorder.trigger = (TRIGGER_DEFAULT, "0")
            handler = _COMMANDS.get(mnemonic)
            if handler is None:
                self.error = E_UNKNOWN
                return None
            try:
                lines = handler(self, args, t, wall)
            except _GCSError as exc:
                self.error = exc.code
                return None
        if lines is None:
            return None
        lines[0] = prefix + lines[0]
        out = " \n".join(lines).encode("cp1252", errors="replace") + b"\n"
        if self.nul_prefix and len(lines) > 1:
            out = b"\x00" + out
        return out

    # ------------------------------------------------------------ argument helpers
    @staticmethod
    def _nargs(args: list[str], lo: int, hi: int) -> None:
        if len(args) < lo:
            raise _GCSError(E_MISSING)
        if len(args) > hi:
            raise _GCSError(E_NPARAMS)

    @staticmethod
    def _axis(tok: str) -> None:
        if tok != "1":
            raise _GCSError(E_AXIS)

    @staticmethod
    def number(tok: str) -> float:
        """A GCS number argument; error 25 if it is not one."""
        if not _NUMBER.fullmatch(tok):
            raise _GCSError(E_FLOAT)
        x = float(tok)
        if not math.isfinite(x):
            raise _GCSError(E_FLOAT)
        return x

    @staticmethod
    def _flag(tok: str) -> bool:
        if not _INTEGER.fullmatch(tok):
            raise _GCSError(E_SYNTAX)
        v = int(tok)
        if v not in (0, 1):
            raise _GCSError(E_RANGE)
        return v == 1

    def _axis_query(self, args: list[str]) -> None:
        self._nargs(args, 0, 1)
        if args:
            self._axis(args[0])

    def _axis_value(self, args: list[str]) -> str:
        self._nargs(args, 2, 2)
        self._axis(args[0])
        return args[1]

    def _motion_allowed(self) -> None:
        if not self.servo or self.referencing is not None or not (self.referenced
                                                                   or not self.ron):
            raise _GCSError(E_NOT_ALLOWED)

    @staticmethod
    def _param(tok: str) -> _Param:
        try:
            pid = int(tok, 16) if tok[:2].lower() == "0x" else int(tok, 10)
        except ValueError:
            raise _GCSError(E_PARAM) from None
        param = PARAMETERS.get(pid)
        if param is None:
            raise _GCSError(E_PARAM)
        return param

    def _param_value(self, param: _Param, value: Value | None = None) -> str:
        """A parameter's value as ``SPA?`` gives it (the volatile one unless ``value``)."""
        value = param.get(self) if value is None else value
        if param.kind == "FLOAT":
            return self._fmt(float(value))
        return str(value)

    def _writable(self, param: _Param) -> _Param:
        if param.level > self.ccl:
            raise _GCSError(E_PROTECTED)
        return param

    def _password(self, tok: str) -> None:
        if tok != NV_PASSWORD:
            raise _GCSError(E_PASSWORD)

    def set_velocity(self, v: float, t: float) -> None:
        if not MIN_VELOCITY <= v <= self.max_velocity:
            raise _GCSError(E_VEL_LIMIT)
        self.velocity = v
        if self._traj.moving(t) and self.referencing is None:
            self._replan(t, self.target, v)

    def set_accel(self, attr: str, a: float, t: float) -> None:
        limit = self.max_acceleration if attr == "acc" else self.max_deceleration
        if not MIN_ACCELERATION <= a <= limit:
            raise _GCSError(E_RANGE)
        setattr(self, attr, a)
        if self._traj.moving(t) and self.referencing is None:
            self._replan(t, self.target, self.velocity)

    # ------------------------------------------------------------ commands
    def _c_idn(self, args, t, wall):
        return [self.idn]

    def _c_csv(self, args, t, wall):
        self._nargs(args, 0, 0)
        return ["2.0"]

    def _c_hlp(self, args, t, wall):
        self._nargs(args, 0, 0)
        return (["The following commands are valid:"]
                + [f"{m} {d}" for m, d in COMMAND_HELP] + ["end of help"])

    def _c_hpa(self, args, t, wall):
        self._nargs(args, 0, 0)
        return (["The following parameters are valid:"]
                + [f"0x{p.pid:X}=\t{p.level}\t1\t{p.kind}\t{p.group}\t{p.text}"
                   for p in PARAMETERS.values()] + ["end of help"])

    def _c_ver(self, args, t, wall):  # line format per MS249E; the names are *unconfirmed*
        self._nargs(args, 0, 0)
        return [f"FW_ARM: V{self.firmware}", "FW_FPGA: V01.000"]

    def _c_err(self, args, t, wall):
        self._nargs(args, 0, 0)
        code, self.error = self.error, E_OK
        return [str(code)]

    def _c_sai(self, args, t, wall):
        self._nargs(args, 0, 1)
        if args and args[0].upper() != "ALL":
            raise _GCSError(E_SYNTAX)
        return ["1"]

    def _c_cst_q(self, args, t, wall):
        self._axis_query(args)
        return [f"1={self.stage_name}"]

    def _c_cst(self, args, t, wall):
        self.stage_name = self._axis_value(args)
        return None

    def _c_svo(self, args, t, wall):
        on = self._flag(self._axis_value(args))
        if not on:
            self._release(t)
        elif not self.servo:
            self.servo = True
            self._stop_now(t)
        return None

    def _c_svo_q(self, args, t, wall):
        self._axis_query(args)
        return [f"1={int(self.servo)}"]

    def _c_ron(self, args, t, wall):
        self.ron = self._flag(self._axis_value(args))
        return None

    def _c_ron_q(self, args, t, wall):
        self._axis_query(args)
        return [f"1={int(self.ron)}"]

    def _c_lim_q(self, args, t, wall):
        self._axis_query(args)
        return [f"1={int(not self.has_no_limit_switches)}"]

    def _c_trs_q(self, args, t, wall):
        self._axis_query(args)
        return [f"1={int(self.has_reference_switch)}"]

    def _reference(self, args: list[str], t: float, kind: str) -> None:
        """Start the reference move ``kind`` ("FRF", "FNL" or "FPL") at time t (s); no reply."""
        self._nargs(args, 0, 1)
        if args:
            self._axis(args[0])
        if not self.servo:
            raise _GCSError(E_NOT_ALLOWED)
        goal = {"FRF": self.reference_position, "FNL": self.switches[0],
                "FPL": self.switches[1]}[kind]
        x, v = self._traj.state(t)
        self._into_switch = False
        self._set_traj(plan_move(t, x, v, goal, min(self.reference_velocity, self.max_velocity),
                                 self.acc, self.dec))
        self.referencing = kind
        self.referenced = False

    def _c_frf(self, args, t, wall):
        return self._reference(args, t, "FRF")

    def _c_fnl(self, args, t, wall):
        return self._reference(args, t, "FNL")

    def _c_fpl(self, args, t, wall):
        return self._reference(args, t, "FPL")

    def _c_frf_q(self, args, t, wall):
        self._axis_query(args)
        return [f"1={int(self.referenced)}"]

    def _c_pos(self, args, t, wall):
        x = self.number(self._axis_value(args))
        if self.ron or self._traj.moving(t):
            raise _GCSError(E_NOT_ALLOWED)  # *unconfirmed* code
        if abs(x) > MAX_POSITION_SET:
            raise _GCSError(E_POS_LIMIT)
        self.offset = x - self._span.actual(t)[0]
        self.target = x
        return None

    def _c_pos_q(self, args, t, wall):
        self._axis_query(args)
        return [f"1={self._fmt_pos(self._counter(t))}"]

    def _move(self, target: float, t: float) -> None:
        self._motion_allowed()
        lo, hi = self.travel
        if not lo <= target <= hi:
            raise _GCSError(E_POS_LIMIT)
        self.target = target
        self._replan(t, target, self.velocity)
        if self.recorder.trigger[0] == TRIGGER_POSITION_COMMAND:
            self.recorder.start(t)

    def _c_mov(self, args, t, wall):
        self._move(self.number(self._axis_value(args)), t)
        return None

    def _c_mvr(self, args, t, wall):
        self._move(self.target + self.number(self._axis_value(args)), t)
        return None

    def _c_mov_q(self, args, t, wall):
        self._axis_query(args)
        return [f"1={self._fmt_pos(self.target)}"]

    def _c_vel(self, args, t, wall):
        self.set_velocity(self.number(self._axis_value(args)), t)
        return None

    def _c_vel_q(self, args, t, wall):
        self._axis_query(args)
        return [f"1={self._fmt(self.velocity)}"]

    def _c_acc(self, args, t, wall):
        self.set_accel("acc", self.number(self._axis_value(args)), t)
        return None

    def _c_dec(self, args, t, wall):
        self.set_accel("dec", self.number(self._axis_value(args)), t)
        return None

    def _c_acc_q(self, args, t, wall):
        self._axis_query(args)
        return [f"1={self._fmt(self.acc)}"]

    def _c_dec_q(self, args, t, wall):
        self._axis_query(args)
        return [f"1={self._fmt(self.dec)}"]

    def _c_ont_q(self, args, t, wall):
        self._axis_query(args)
        return [f"1={int(self.on_target(t))}"]

    def _c_stp(self, args, t, wall):
        self._nargs(args, 0, 0)
        self._stop_now(t)
        self.error = E_STOPPED
        return None

    def _c_hlt(self, args, t, wall):
        self._nargs(args, 0, 1)
        if args:
            self._axis(args[0])
        x, v = self._traj.state(t)
        self.referencing = None
        self._into_switch = False
        traj = plan_brake(t, x, v, self.dec)
        self._set_traj(traj)
        self.target = traj.x_end + self.offset
        self.error = E_STOPPED
        return None

    def _c_tmn_q(self, args, t, wall):
        self._axis_query(args)
        return [f"1={self._fmt_pos(self.travel[0])}"]

    def _c_tmx_q(self, args, t, wall):
        self._axis_query(args)
        return [f"1={self._fmt_pos(self.travel[1])}"]

    def _param_lines(self, args: list[str], memory: dict[int, Value] | None) -> list[str]:
        """``SPA?`` (memory None: the volatile values) / ``SEP?`` reply lines."""
        def value(p: _Param) -> str:
            return self._param_value(p, None if memory is None else memory[p.pid])

        self._nargs(args, 0, 2)
        if len(args) < 2:
            if args:
                self._axis(args[0])
            return [f"1 0x{p.pid:X}={value(p)}" for p in PARAMETERS.values()]
        self._axis(args[0])
        return [f"1 {args[1]}={value(self._param(args[1]))}"]

    def _c_spa_q(self, args, t, wall):
        return self._param_lines(args, None)

    def _c_sep_q(self, args, t, wall):
        return self._param_lines(args, self._eeprom)

    def _c_spa(self, args, t, wall):
        self._nargs(args, 3, 3)
        self._axis(args[0])
        param = self._writable(self._param(args[1]))
        param.apply(self, param.parse(self, args[2]), t)
        return None

    def _c_sep(self, args, t, wall):      # SEP <password> <axis> <parameter> <value>
        self._nargs(args, 4, 4)
        self._password(args[0])
        self._axis(args[1])
        param = self._writable(self._param(args[2]))
        self._eeprom[param.pid] = param.parse(self, args[3])
        return None

    def _selected(self, args: list[str]) -> list[_Param]:
        """The parameters ``[<axis> <parameter>]`` names (all without arguments)."""
        if not args:
            return list(PARAMETERS.values())
        self._nargs(args, 2, 2)
        self._axis(args[0])
        return [self._param(args[1])]

    def _c_wpa(self, args, t, wall):      # WPA <password> [<axis> <parameter>]
        self._nargs(args, 1, 3)
        self._password(args[0])
        for param in self._selected(args[1:]):
            self._eeprom[param.pid] = param.get(self)
        return None

    def _c_rpa(self, args, t, wall):      # RPA [<axis> <parameter>]
        for param in self._selected(args):
            param.apply(self, self._eeprom[param.pid], t)
        return None

    def _c_ccl(self, args, t, wall):      # CCL <level> [<password>] (p. 133)
        self._nargs(args, 1, 2)
        if not _INTEGER.fullmatch(args[0]):
            raise _GCSError(E_SYNTAX)
        level = int(args[0])
        if level not in (0, _LEVEL_1):
            raise _GCSError(E_RANGE)
        if level > 0 and (len(args) < 2 or args[1].upper() != CCL_PASSWORD):
            raise _GCSError(E_PASSWORD)
        self.ccl = level
        return None

    def _c_ccl_q(self, args, t, wall):
        self._nargs(args, 0, 0)
        return [str(self.ccl)]

    def _c_tcv_q(self, args, t, wall):    # the profile generator's velocity
        self._axis_query(args)
        return [f"1={self._fmt(self._traj.state(t)[1])}"]

    def _c_ste(self, args, t, wall):      # STE <axis> <amplitude>: a step, recorded
        amplitude = self.number(self._axis_value(args))
        self._move(self.target + amplitude, t)
        if self.recorder.trigger[0] == TRIGGER_DEFAULT:
            self.recorder.start(t)
        return None

    # ------------------------------------------------------------ data recorder (pp. 145-157)
    def _table(self, tok: str) -> int:
        if not _INTEGER.fullmatch(tok):
            raise _GCSError(E_SYNTAX)
        table = int(tok)
        if not 1 <= table <= TABLES:
            raise _GCSError(E_RECORD_TABLE)
        return table

    def _tables(self, args: list[str]) -> list[int]:
        return [self._table(a) for a in args] if args else list(range(1, TABLES + 1))

    def _c_drc(self, args, t, wall):      # DRC <table> <source> <option>
        self._nargs(args, 3, 3)
        table = self._table(args[0])
        if args[1] != "1":
            raise _GCSError(E_RECORD_SOURCE)
        if not _INTEGER.fullmatch(args[2]):
            raise _GCSError(E_SYNTAX)
        option = int(args[2])
        if option not in RECORD_OPTIONS:
            raise _GCSError(E_RECORD_OPTION)
        self.recorder.stop()
        self.recorder.config[table - 1] = (args[1], option)
        return None

    def _c_drc_q(self, args, t, wall):
        return [f"{i}={self.recorder.config[i - 1][0]} {self.recorder.config[i - 1][1]}"
                for i in self._tables(args)]

    def _c_drt(self, args, t, wall):      # DRT <table, 0 = all> <source> <value>
        self._nargs(args, 3, 3)
        if args[0] != "0":
            self._table(args[0])
        if not _INTEGER.fullmatch(args[1]):
            raise _GCSError(E_SYNTAX)
        source = int(args[1])
        if source not in TRIGGER_OPTIONS:
            raise _GCSError(E_RANGE)
        self.recorder.trigger = (source, args[2])
        return None

    def _c_drt_q(self, args, t, wall):
        source, value = self.recorder.trigger
        return [f"{i}={source} {value}" for i in self._tables(args)]

    def _c_rtr(self, args, t, wall):
        self._nargs(args, 1, 1)
        if not _INTEGER.fullmatch(args[0]):
            raise _GCSError(E_SYNTAX)
        rate = int(args[0])
        if not 1 <= rate <= 65535:
            raise _GCSError(E_RANGE)
        self.recorder.stop()
        self.recorder.rate = rate
        return None

    def _c_rtr_q(self, args, t, wall):
        self._nargs(args, 0, 0)
        return [str(self.recorder.rate)]

    def _c_tnr_q(self, args, t, wall):
        self._nargs(args, 0, 0)
        return [str(TABLES)]

    def _c_drl_q(self, args, t, wall):
        n = len(self.recorder.points)
        return [f"{i}={n if self.recorder.config[i - 1][1] else 0}" for i in self._tables(args)]

    def _c_drr_q(self, args, t, wall):    # DRR? [<start> <count> [{<table>}]]
        rec = self.recorder
        if len(args) == 1:
            raise _GCSError(E_MISSING)
        numbers = []
        for tok in args[:2]:
            if not _INTEGER.fullmatch(tok):
                raise _GCSError(E_SYNTAX)
            numbers.append(int(tok))
        start, count = numbers if numbers else (1, max(len(rec.points), 1))
        tables = (self._tables(args[2:]) if args[2:] else
                  [i for i in range(1, TABLES + 1) if rec.config[i - 1][1]])
        if start < 1 or count < 1 or start + count - 1 > POINTS:
            raise _GCSError(E_RANGE)
        if not tables or any(not rec.config[i - 1][1] for i in tables):
            raise _GCSError(E_TABLE_OFF)
        if start > len(rec.points):
            raise _GCSError(E_NOT_RECORDED)
        rows = rec.points[start - 1:start - 1 + count]
        header = ["# REM C-863", "#", "# VERSION = 1", "# TYPE = 1", "# SEPARATOR = 32",
                  f"# DIM = {len(tables)}", f"# SAMPLE_TIME = {rec.sample_time:.6f}",
                  f"# NDATA = {len(rows)}", "#"]
        for k, i in enumerate(tables):
            source, option = rec.config[i - 1]
            header.append(f"# NAME{k} = {RECORD_OPTIONS[option]} AXIS:{source}")
        header.append("# END_HEADER")
        return header + [" ".join(f"{row[i - 1]:.6f}" for i in tables) for row in rows]

    def _c_hdr_q(self, args, t, wall):
        self._nargs(args, 0, 0)
        return (["#RecordOptions"] + [f"{k}={v}" for k, v in RECORD_OPTIONS.items()]
                + ["#TriggerOptions"] + [f"{k}={v}" for k, v in TRIGGER_OPTIONS.items()]
                + ["#Additional information", f"{TABLES} data recorder tables",
                   f"{POINTS} datapoints per table",
                   "record rate (RTR) in servo cycles of 50 us", "end of help"])

    def _c_srg_q(self, args, t, wall):
        self._nargs(args, 0, 2)
        if args:
            self._nargs(args, 2, 2)
            self._axis(args[0])
            if args[1] != "1":
                raise _GCSError(E_RANGE)
        return [f"1 1=0x{self.status_register(t):X}"]

    def _c_dio(self, args, t, wall):
        self._nargs(args, 2, 2)
        if args[0] not in ("1", "2", "3", "4"):
            raise _GCSError(E_RANGE)
        bit = 1 << (int(args[0]) - 1)
        self.dio = (self.dio | bit) if self._flag(args[1]) else (self.dio & ~bit)
        return None

    def _c_dio_q(self, args, t, wall):
        self._nargs(args, 0, 1)
        lines = [f"{i}=0" for i in (1, 2, 3, 4)]  # inputs are not wired in the emulator
        if args:
            if args[0] not in ("1", "2", "3", "4"):
                raise _GCSError(E_RANGE)
            return [lines[int(args[0]) - 1]]
        return lines

    def _c_tio_q(self, args, t, wall):
        self._nargs(args, 0, 0)
        return ["I=4", "O=4"]

    def _c_rbt(self, args, t, wall):
        self._nargs(args, 0, 0)
        self._power_up(t)
        self._deaf_until = (time.monotonic() if wall is None else wall) + self.reboot_time
        self._buf.clear()
        return None


_COMMANDS = {
    "*IDN?": C863Model._c_idn, "CSV?": C863Model._c_csv, "HLP?": C863Model._c_hlp,
    "HPA?": C863Model._c_hpa, "VER?": C863Model._c_ver, "ERR?": C863Model._c_err,
    "SAI?": C863Model._c_sai, "CST?": C863Model._c_cst_q, "CST": C863Model._c_cst,
    "SVO": C863Model._c_svo, "SVO?": C863Model._c_svo_q, "RON": C863Model._c_ron,
    "RON?": C863Model._c_ron_q, "LIM?": C863Model._c_lim_q, "TRS?": C863Model._c_trs_q,
    "FRF": C863Model._c_frf, "FNL": C863Model._c_fnl, "FPL": C863Model._c_fpl,
    "FRF?": C863Model._c_frf_q, "POS": C863Model._c_pos, "POS?": C863Model._c_pos_q,
    "MOV": C863Model._c_mov, "MOV?": C863Model._c_mov_q, "MVR": C863Model._c_mvr,
    "VEL": C863Model._c_vel, "VEL?": C863Model._c_vel_q, "ACC": C863Model._c_acc,
    "ACC?": C863Model._c_acc_q, "DEC": C863Model._c_dec, "DEC?": C863Model._c_dec_q,
    "ONT?": C863Model._c_ont_q, "STP": C863Model._c_stp, "HLT": C863Model._c_hlt,
    "TMN?": C863Model._c_tmn_q, "TMX?": C863Model._c_tmx_q, "SPA?": C863Model._c_spa_q,
    "SPA": C863Model._c_spa, "SRG?": C863Model._c_srg_q, "DIO": C863Model._c_dio,
    "DIO?": C863Model._c_dio_q, "TIO?": C863Model._c_tio_q, "RBT": C863Model._c_rbt,
    "SEP": C863Model._c_sep, "SEP?": C863Model._c_sep_q, "WPA": C863Model._c_wpa,
    "RPA": C863Model._c_rpa, "CCL": C863Model._c_ccl, "CCL?": C863Model._c_ccl_q,
    "TCV?": C863Model._c_tcv_q, "STE": C863Model._c_ste, "DRC": C863Model._c_drc,
    "DRC?": C863Model._c_drc_q, "DRT": C863Model._c_drt, "DRT?": C863Model._c_drt_q,
    "RTR": C863Model._c_rtr, "RTR?": C863Model._c_rtr_q, "TNR?": C863Model._c_tnr_q,
    "DRL?": C863Model._c_drl_q, "DRR?": C863Model._c_drr_q, "HDR?": C863Model._c_hdr_q,
}
