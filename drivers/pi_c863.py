"""PI C-863 Mercury servo controller (GCS 2.0 over pyserial) as a softrig :class:`Stage`.

The controller speaks millimetres and mm/s (M-451 stage); this driver speaks metres and m/s
and maps the direction with ``axis_sign`` (+1: interface position = controller position,
-1: the controller counts the other way). The interface position increases as the plate moves
down into the packing (see :mod:`drivers.interfaces`).

Wire protocol (``../shared/HARDWARE.md``, "PI C-863 Mercury controller"):

- one command per line, LF only (never CR), cp1252;
- a reply ends at the first LF *not* preceded by a space (``" \\n"`` continues a multi-line
  reply); a leading ``\\x00`` is stripped;
- single-character commands ``#4`` ``#5`` ``#7`` ``#24`` are sent as the bare byte, no LF;
- with a daisy-chain ``address`` every line is sent as ``"<address> <command>"`` and the first
  reply line must carry the prefix ``"0 <address> "``.

Errors: after each state-changing command the driver sends ``ERR?`` in the same write (can be
switched off for the motion hot path with ``check_errors=False``) and raises the exception of
:mod:`drivers.errors` that matches the controller code (:func:`error_for_code`); the exception's
``code`` and ``vendor_text`` carry the controller's code and its documented meaning (the whole
GCS table of MS249E, :mod:`drivers.gcs_errors`). Error 10 (stopped by command) after
``stop``/``halt`` is expected and cleared silently. The first fault of a motion (1024 motion
error, 216 limit switch, ... :data:`FAULT_CODES`) is kept as :attr:`C863Stage.first_fault`
until ``recover()`` or the next accepted move: a later code that follows from it (5 for the
next ``MOV`` after 1024) is raised as that first fault, naming both codes.

Connect is tolerant (see :meth:`C863Stage.connect`): only what a run needs is mandatory; a
query the firmware does not answer is listed in ``info.extra["unsupported"]``. A reconnect
verifies model and serial number (``*IDN?``) and refuses any other controller
(:class:`~drivers.errors.WrongDevice`). :meth:`C863Stage.recover` brings the controller back
from a fault as the manual documents (read the error, ``SVO 1 1`` after 1024, ``CLR`` after
216 where offered).

Faults never hang the caller: every exchange has one deadline (``timeout`` seconds, wall time)
and raises :class:`DeviceTimeout` (no complete reply), :class:`ReplyError` (garbled or
unexpected reply) or :class:`ConnectionLost` (the port vanished: read/write raised; the port is
closed and ``connect()`` may be called again). After a timeout or a garbled reply the next
exchange first resynchronises (flush, ``*IDN?``, discard stale replies until the identity
arrives, ``ERR?``) within its own deadline; ``stop``/``halt`` write their bytes first, without
waiting for that.

Threads: one lock around each command/reply exchange, so a position poller and the runner can
share the driver. The one exception is :meth:`C863Stage.stop`, which writes the ``#24`` byte at
once, even while another thread is inside an exchange (the controller picks control bytes out
of a line wherever they appear), and then confirms under the lock.
"""
from __future__ import annotations

import collections
import logging
import math
import re
import threading
import time
from contextlib import contextmanager
from typing import Any, Callable, Iterator, TypeVar

import numpy as np
import serial

from core import settings as kinds
from core.settings import Setting

from . import gcs_recording
from .clock import Clock, MonotonicClock
from .errors import (
    ConnectionLost,
    DeviceError,
    DeviceTimeout,
    LimitExceeded,
    LimitSwitchError,
    MotionError,
    NotReady,
    ReplyError,
    WrongDevice,
)
from .gcs_errors import error_text
from .interfaces import DeviceInfo, Stage, StageHealth
from .rig import RigConfigError, RigContext
from .settings import integer, positive

try:  # termios.error is raised by pyserial's flush calls on a vanished port (POSIX only)
    import termios as _termios

    _SERIAL_ERRORS: tuple[type[BaseException], ...] = (serial.SerialException, OSError,
                                                      _termios.error)
except ImportError:  # pragma: no cover - Windows
    _SERIAL_ERRORS = (serial.SerialException, OSError)

log = logging.getLogger(__name__)

T = TypeVar("T")

#: Error code 10: set by ``#24``, ``STP`` and ``HLT``; expected after stop()/halt().
STOPPED_BY_COMMAND = 10
NOT_ALLOWED = 5
LIMIT_SWITCH = 216
MOTION_ERROR = 1024
#: Codes after which the axis has stopped (or lost closed-loop control) without being told
#: to: the first of these since the last successful ``recover()``/move is a motion's cause and
#: is never masked by the consequences that follow it (e.g. error 5 for the next ``MOV``).
FAULT_CODES = frozenset({MOTION_ERROR, LIMIT_SWITCH, 214, 215, 45, 49, 504, 506, 604})
_NOT_READY_CODES = frozenset({NOT_ALLOWED, 84, 88, 63, 1005, 50})
_LIMIT_CODES = frozenset({7, 8, 17, 27, 42, 66, 302})
_PROTOCOL_CODES = frozenset({1, 2, 3, 15, 16, 22, 23, 24, 25, 26, 54, 76, 301, 304, 307})

CTRL_STATUS = b"\x04"   # #4 status register
#: bits of the status register (#4, SRG?), MS249E p. 126
STATUS_NEGATIVE_LIMIT, STATUS_POSITIVE_LIMIT = 1 << 0, 1 << 2
STATUS_ERROR, STATUS_SERVO = 1 << 8, 1 << 12
CTRL_MOTION = b"\x05"   # #5 motion status
CTRL_READY = b"\x07"    # #7 controller ready
CTRL_STOP = b"\x18"     # #24 stop all axes
READY_BYTE = 0xB1
BUSY_BYTE = 0xB0

REFERENCE_METHODS = ("FRF", "FNL", "FPL")
MAX_REPLY_BYTES = 65536
#: s: the least write timeout of the port. A command of a few bytes is taken by the port at
#: once; pyserial also reports a timeout when the write call as a whole took longer (the
#: process descheduled on a loaded machine, the bytes written all the same), which with the
#: reply timeout of a fast rig (0.2 s) failed a connect now and then
MIN_WRITE_TIMEOUT = 1.0


def error_for_code(code: int, *, device: str = "", context: str = "") -> DeviceError:
    """The exception for a non-zero controller error code, with the code and its documented
    meaning (:mod:`drivers.gcs_errors`) attached.

    Mapping: 1024 → MotionError; 216 → LimitSwitchError; 5 and other "not now" codes (84
    motor off, 88, 63, 1005 busy, 50) → NotReady; 7, 8, 17 and other out-of-range codes →
    LimitExceeded; syntax and framing codes (1, 2, 3, 15, 24, 25, 26, 54, 307, ...) →
    ReplyError; anything else (incl. 10 outside stop/halt) → DeviceError.
    """
    if code == MOTION_ERROR:
        cls: type[DeviceError] = MotionError
    elif code == LIMIT_SWITCH:
        cls = LimitSwitchError
    elif code in _NOT_READY_CODES:
        cls = NotReady
    elif code in _LIMIT_CODES:
        cls = LimitExceeded
    elif code in _PROTOCOL_CODES:
        cls = ReplyError
    else:
        cls = DeviceError
    msg = f"{context}: controller reports an error" if context else "controller reports an error"
    return cls(msg, device=device, code=code, vendor_text=error_text(code))


# --------------------------------------------------------------------------------------------
# Reply parsing (pure functions; every malformed input raises ReplyError, nothing else)
# --------------------------------------------------------------------------------------------

#: GCS number grammar of replies.
FLOAT_RE = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
INT_RE = re.compile(r"[+-]?[0-9]+")
_HEX_RE = re.compile(r"(?:0[xX])?[0-9A-Fa-f]+")


def find_reply_end(buf: bytes | bytearray) -> int:
    """Index just past the LF that ends the first complete reply in ``buf``, or -1.

    A reply ends at the first LF that is not preceded by a space (space + LF continues a
    multi-line reply).
    """
    i = buf.find(b"\n")
    while i != -1:
        if i == 0 or buf[i - 1] != 0x20:
            return i + 1
        i = buf.find(b"\n", i + 1)
    return -1


def decode_reply(raw: bytes, prefix: str = "") -> list[str]:
    """Split one complete reply (ending in LF) into its lines, without terminators.

    Leading ``\\x00`` bytes are stripped (from the reply and from each line). With a daisy-chain
    ``prefix`` (e.g. ``"0 1 "``) the first line must start with it; it is removed.
    Raises ReplyError for an incomplete reply, bytes that are not cp1252, control
    characters other than TAB (``HPA?`` separates its fields with TABs) inside a line, or a
    missing/wrong prefix.
    """
    raw = bytes(raw).lstrip(b"\x00")
    if not raw.endswith(b"\n") or find_reply_end(raw) != len(raw):
        raise ReplyError(f"incomplete or run-on reply {raw[:80]!r}")
    body = raw[:-1]
    parts = body.split(b" \n")
    lines = []
    for part in parts:
        part = part.lstrip(b"\x00")
        try:
            text = part.decode("cp1252")
        except UnicodeDecodeError as exc:
            raise ReplyError(f"reply is not cp1252 text: {raw[:80]!r}") from exc
        if any((ord(c) < 0x20 and c != "\t") or ord(c) == 0x7F for c in text):
            raise ReplyError(f"control character in reply line {part[:80]!r}")
        lines.append(text)
    if prefix:
        if not lines[0].startswith(prefix):
            raise ReplyError(f"reply {lines[0][:80]!r} lacks the daisy-chain prefix {prefix!r}")
        lines[0] = lines[0][len(prefix):]
    return lines


def single_line(lines: list[str]) -> str:
    """The only line of a reply; ReplyError if there are several."""
    if len(lines) != 1:
        raise ReplyError(f"expected a one-line reply, got {len(lines)} lines: {lines[:3]!r}")
    return lines[0]


def parse_float(text: str) -> float:
    """A GCS number (sign and zero padding allowed, e.g. ``+0001.2500``) as a finite float."""
    s = text.strip()
    if not FLOAT_RE.fullmatch(s):
        raise ReplyError(f"not a number: {text[:80]!r}")
    value = float(s)
    if not math.isfinite(value):
        raise ReplyError(f"number out of range: {text[:80]!r}")
    return value


def parse_int(text: str) -> int:
    """A decimal integer such as the reply to ``ERR?``."""
    s = text.strip()
    if not INT_RE.fullmatch(s):
        raise ReplyError(f"not an integer: {text[:80]!r}")
    return int(s)


def parse_hex(text: str) -> int:
    """A hexadecimal value with or without ``0x`` (replies to ``#4`` and ``#5``)."""
    s = text.strip()
    if not _HEX_RE.fullmatch(s):
        raise ReplyError(f"not a hexadecimal value: {text[:80]!r}")
    return int(s, 16)


def parse_keyed(line: str, key: str) -> str:
    """The value of a ``key=value`` line; the key must match ``key``.

    Keys are compared token by token; numeric tokens by value, so ``1 0xA``, ``1 0XA`` and
    ``1 10`` are the same parameter key.
    """
    head, sep, value = line.partition("=")
    if not sep:
        raise ReplyError(f"reply {line[:80]!r} is not of the form {key}=<value>")
    if not _same_key(head, key):
        raise ReplyError(f"reply {line[:80]!r} answers {head.strip()!r}, expected {key!r}")
    return value


def _same_key(got: str, want: str) -> bool:
    a, b = got.split(), want.split()
    if len(a) != len(b):
        return False
    for x, y in zip(a, b):
        if x == y:
            continue
        try:
            if int(x, 0) != int(y, 0):
                return False
        except ValueError:
            return False
    return True


def parse_ready(raw: bytes) -> bool:
    """Reply to ``#7``: True for 0xB1 (ready), False for 0xB0 (busy); else ReplyError."""
    data = bytes(raw).lstrip(b"\x00")
    if data == bytes((READY_BYTE, 0x0A)):
        return True
    if data == bytes((BUSY_BYTE, 0x0A)):
        return False
    raise ReplyError(f"unexpected reply to #7: {bytes(raw)[:80]!r}")


def looks_like_idn(line: str) -> bool:
    """True for a line shaped like a PI ``*IDN?`` reply (at least four comma-separated fields)."""
    return line.count(",") >= 3


def format_number(x: float) -> str:
    """A float as GCS fixed-point text with up to 6 decimals (1 nm in mm), no exponent."""
    s = f"{x:.6f}".rstrip("0").rstrip(".")
    return "0" if s in ("", "-0") else s


# --------------------------------------------------------------------------------------------
# The driver
# --------------------------------------------------------------------------------------------

class C863Stage(Stage):
    """A PI C-863 Mercury controller with one axis (the M-451 stage), as a ``Stage``.

    Args:
        name: device name used in messages and exceptions.
        port: serial port or any pyserial URL (``/dev/ttyUSB0``, ``/dev/pts/7``,
            ``rfc2217://host:port``, ``socket://host:port``), opened with
            ``serial.serial_for_url``.
        baudrate: baud rate (default 115200; the factory default is unconfirmed).
        rtscts: RTS/CTS hardware handshake.
        timeout: seconds (wall time) allowed for one command/reply exchange, > 0.
        address: daisy-chain device number 1–16, or None for unaddressed commands.
        axis: the controller's axis identifier (the C-863 has ``"1"``).
        axis_sign: +1 or -1; interface position (m) = axis_sign × controller position (mm)/1000.
        reference_method: ``"FRF"`` (reference switch), ``"FNL"`` (negative limit switch) or
            ``"FPL"`` (positive limit switch).
        check_errors: send ``ERR?`` after ``set_velocity``/``move_to``/``command`` (True) or
            not (faster, errors then go unnoticed until the next check). Referencing, stop,
            halt and recover always check.
        poll_interval: s of rig time between polls while referencing or waiting for a move.
        clock: the rig clock used for waiting (reference, wait_until_still); serial timeouts
            are always wall time.
        exclusive: lock the port against other processes (POSIX).
        serial_factory: callable(url, **kwargs) returning a pyserial-like object (for tests);
            default ``serial.serial_for_url``.
    Raises: ValueError for a bad setting.
    """

    #: the controller's code and documented meaning for a refused target / velocity
    target_error: tuple[int, str] | None = (7, error_text(7))
    velocity_error: tuple[int, str] | None = (8, error_text(8))

    def __init__(self, name: str = "stage", *, port: str, baudrate: int = 115200,
                 rtscts: bool = False, timeout: float = 1.0, address: int | None = None,
                 axis: str = "1", axis_sign: int = 1, reference_method: str = "FRF",
                 check_errors: bool = True, poll_interval: float = 0.02,
                 clock: Clock | None = None, exclusive: bool = True,
                 serial_factory: Callable[..., Any] | None = None) -> None:
        if not isinstance(port, str) or not port:
            raise ValueError("port must be a non-empty string (e.g. '/dev/ttyUSB0')")
        baudrate = integer(baudrate, "baudrate", name)
        timeout = positive(timeout, "timeout", name)
        if address is not None and not (isinstance(address, int) and 1 <= address <= 16):
            raise ValueError(f"address must be 1..16 or None, got {address!r}")
        axis = str(axis)
        if not axis or any(c.isspace() for c in axis):
            raise ValueError(f"axis identifier must be a non-empty word, got {axis!r}")
        if axis_sign not in (1, -1):
            raise ValueError(f"axis_sign must be +1 or -1, got {axis_sign!r}")
        reference_method = str(reference_method).upper()
        if reference_method not in REFERENCE_METHODS:
            raise ValueError(f"reference_method must be one of {REFERENCE_METHODS}, "
                             f"got {reference_method!r}")
        poll_interval = positive(poll_interval, "poll_interval", name)
        self.name = name
        self.port = port
        self.baudrate = baudrate
        self.rtscts = bool(rtscts)
        self.timeout = timeout
        #: s: how long a write may block (the port not taking the bytes: flow control)
        self.write_timeout = max(timeout, MIN_WRITE_TIMEOUT)
        self.address = address
        self.axis = axis
        self.axis_sign = int(axis_sign)
        self.reference_method = reference_method
        self.check_errors = bool(check_errors)
        self.poll_interval = poll_interval
        self.exclusive = bool(exclusive)
        self._clock = clock if clock is not None else MonotonicClock()
        self._factory = serial_factory if serial_factory is not None else serial.serial_for_url
        self._axis_bit = 1 << (int(axis) - 1) if axis.isdigit() and 1 <= int(axis) <= 16 else 1
        self._prefix = f"0 {address} " if address is not None else ""
        self._line_prefix = f"{address} " if address is not None else ""
        self._lock = threading.RLock()
        self._ser: Any = None
        self._rx = bytearray()
        self._resync_needed = False
        self._resync_code: int | None = None
        self._limits_mm: tuple[float, float] | None = None
        self._vmax_mm: float | None = None
        self._referenced = False
        self._velocity: float | None = None
        self._info: DeviceInfo | None = None
        self._identity: tuple[str, str] | None = None  # (model, serial) of the first connect
        self._commands: frozenset[str] = frozenset()   # from HLP? (empty if unanswered)
        self._fault: DeviceError | None = None         # first fault since recover()/a move
        self._accel_mm: float | None = None            # min(ACC?, DEC?) at connect, mm/s²
        self._target_mm: float | None = None           # the last MOV target, mm
        self._recording: tuple[int, ...] = ()          # options armed by arm_recorder()
        #: counters for diagnostics: exchanges, resyncs, discarded stale bytes
        self.stats = {"exchanges": 0, "resyncs": 0, "discarded_bytes": 0}
        #: what the last ``recover()`` found and did (see :meth:`recover`)
        self.last_recovery: dict[str, Any] = {}
        #: every non-zero controller code seen (code, meaning, where), the last 50
        self.errors_seen: collections.deque[tuple[int, str, str]] = collections.deque(maxlen=50)

    # ---------------------------------------------------------------- life cycle

    def connect(self) -> DeviceInfo:
        """Open the port and read what a run needs, then what the controller offers.

        Mandatory (a failure raises and closes the port): ``*IDN?`` (a C-863; on a reconnect
        the same model and serial number as at the first connect), ``ERR?`` (clears a pending
        error; every command is checked with it), ``TMN? 1``/``TMX? 1`` (the travel window
        every move is checked against) and the maximum velocity (``SPA? 1 0xA``, or ``VEL?
        1`` — the current velocity then serves as the limit — if the controller does not
        answer ``SPA?``).

        Optional (each sent with ``ERR?`` behind it, so a query the firmware does not know
        costs one round trip and leaves the line in sync): ``CSV?`` (if answered it must be
        2.x), ``SVO? 1``, ``FRF? 1``, ``RON? 1``, ``HLP?`` (commands offered, e.g. ``CLR``),
        ``LIM? 1``, ``TRS? 1``, ``VER?``. What was not answered is listed in
        ``info.extra["unsupported"]`` (query → reason).

        Raises: ConnectionLost (port cannot be opened or vanished), WrongDevice (reconnect to
        another controller; nothing else is sent to it), DeviceTimeout / ReplyError (not a
        C-863, not GCS 2, a mandatory query unanswered or malformed). The port is closed
        again on any failure; ``connect`` may be called again (also after a fault).
        """
        with self._lock:
            self._close_port()
            try:
                ser = self._factory(self.port, baudrate=self.baudrate,
                                    bytesize=serial.EIGHTBITS, parity=serial.PARITY_NONE,
                                    stopbits=serial.STOPBITS_ONE, rtscts=self.rtscts,
                                    timeout=min(self.timeout, 0.05),
                                    write_timeout=self.write_timeout,
                                    exclusive=self.exclusive)
            except _SERIAL_ERRORS + (ValueError,) as exc:
                raise ConnectionLost(f"cannot open serial port {self.port!r}: {exc}",
                                     device=self.name) from exc
            self._ser = ser
            self._rx.clear()
            self._resync_needed = False
            try:
                ser.reset_input_buffer()
                ser.reset_output_buffer()
            except _SERIAL_ERRORS as exc:
                self._close_port()
                raise ConnectionLost(f"port {self.port!r} unusable: {exc}",
                                     device=self.name) from exc
        try:
            idn = self._exchange(self._line("*IDN?"), self._read_idn, "*IDN?")
            model, serial_no, firmware = self._check_identity(idn)
            stale_error = self.error_code()
            extra = self._read_capabilities()
        except BaseException:
            with self._lock:
                self._close_port()
            raise
        with self._lock:
            self._identity = (model, serial_no)
            self._limits_mm = extra["travel_limits_mm"]
            self._vmax_mm = extra["max_velocity_mm_s"]
            self._referenced = bool(extra.get("referenced", False))
            ramps = [extra[k] for k in ("acceleration_mm_s2", "deceleration_mm_s2")
                     if isinstance(extra.get(k), float) and extra[k] > 0]
            self._accel_mm = min(ramps) if ramps else None
            self._velocity = None
            extra.update({"idn": idn, "port": self.port, "address": self.address,
                          "axis_sign": self.axis_sign, "error_at_connect": stale_error,
                          "reference_method": self.reference_method})
            self._info = DeviceInfo(name=self.name, model=model, serial=serial_no,
                                    firmware=firmware, extra=extra)
            return self._info

    def _check_identity(self, idn: str) -> tuple[str, str, str]:
        fields = [f.strip() for f in idn.split(",")]
        model = fields[1] if len(fields) > 1 else ""
        serial_no = fields[2] if len(fields) > 2 else ""
        if not model.upper().startswith("C-863"):
            raise ReplyError(f"*IDN? reply {idn!r} is not a C-863 (model field {model!r})",
                                device=self.name)
        self._verify_same_device(model, serial_no)
        return model, serial_no, fields[3] if len(fields) > 3 else ""

    def _verify_same_device(self, model: str, serial_no: str) -> None:
        if self._identity is None or self._identity == (model, serial_no):
            return
        expected = f"{self._identity[0]} s/n {self._identity[1]}"
        found = f"{model} s/n {serial_no}"
        with self._lock:
            self._close_port()
        raise WrongDevice(f"port {self.port!r} now answers as {found}, not {expected} (the "
                          f"controller first connected); it is not commanded. Find the right "
                          f"port (e.g. a /dev/serial/by-id/ link) and connect again",
                          device=self.name, expected=expected, found=found)

    def _read_capabilities(self) -> dict[str, Any]:
        """The queries after ``*IDN?``/``ERR?`` (see :meth:`connect`), as ``info.extra``."""
        unsupported: dict[str, str] = {}
        a = self.axis

        def optional(command: str, key: str | None, parse: Callable[[Any], T]) -> T | None:
            value, reason = self._probe(command, key, parse)
            if reason is not None:
                unsupported[command] = reason
            return value

        def mandatory(command: str, key: str | None, parse: Callable[[Any], T],
                      why: str) -> T:
            value, reason = self._probe(command, key, parse)
            if value is None:
                raise ReplyError(f"{command} unanswered ({reason}): {why}", device=self.name)
            return value

        extra: dict[str, Any] = {"unsupported": unsupported}
        gcs = optional("CSV?", None, parse_float)
        if gcs is not None and not 2.0 <= gcs < 3.0:
            raise ReplyError(f"GCS version {gcs} is not 2.x", device=self.name)
        extra["gcs_version"] = gcs
        need = "the travel window is needed to check every move"
        tmn = mandatory("TMN?", a, parse_float, need)
        tmx = mandatory("TMX?", a, parse_float, need)
        if not tmn < tmx:
            raise ReplyError(f"travel limits TMN={tmn} mm, TMX={tmx} mm are not ordered",
                                device=self.name)
        extra["travel_limits_mm"] = (tmn, tmx)
        vmax = optional("SPA?", f"{a} 0xA", parse_float)
        extra["max_velocity_source"] = "SPA? 1 0xA"
        if vmax is None:
            vmax = mandatory("VEL?", a, parse_float, "without SPA? 1 0xA the current "
                             "velocity is the only known velocity limit")
            extra["max_velocity_source"] = "VEL? (SPA? 1 0xA unanswered)"
        if not vmax > 0:
            raise ReplyError(f"maximum velocity {vmax} mm/s is not > 0", device=self.name)
        extra["max_velocity_mm_s"] = vmax
        for key, command, parse in (("servo", "SVO?", _parse_bool),
                                    ("acceleration_mm_s2", "ACC?", parse_float),
                                    ("deceleration_mm_s2", "DEC?", parse_float),
                                    ("referenced", "FRF?", _parse_bool),
                                    ("reference_mode", "RON?", _parse_bool),
                                    ("limit_switches", "LIM?", _parse_bool),
                                    ("reference_switch", "TRS?", _parse_bool)):
            value = optional(command, a, parse)
            if value is not None:
                extra[key] = value
        help_lines = optional("HLP?", None, _lines)
        self._commands = frozenset(_mnemonics(help_lines or []))
        extra["commands"] = len(self._commands)
        versions = optional("VER?", None, _lines)
        if versions is not None:
            extra["versions"] = versions
        return extra

    def close(self) -> None:
        """Close the port (motion is not stopped). Safe to call at any time, also twice."""
        with self._lock:
            self._close_port()

    @property
    def connected(self) -> bool:
        ser = self._ser
        return ser is not None and bool(getattr(ser, "is_open", True))

    @property
    def info(self) -> DeviceInfo | None:
        """What ``connect`` read, or None before the first successful connect."""
        return self._info

    @property
    def supported_commands(self) -> frozenset[str]:
        """Mnemonics the controller listed in ``HLP?`` at connect (empty if unanswered)."""
        return self._commands

    @property
    def acceleration(self) -> float | None:
        """The smaller of ``ACC?`` and ``DEC?`` read at connect, in m/s² (None if not
        answered)."""
        return None if self._accel_mm is None else self._accel_mm / 1000.0

    def health(self) -> StageHealth:
        """``#4`` (the status register, usable while the controller moves); when its error
        flag (bit 8) is set, ``ERR?`` too, so that the error is read (and latched as the
        motion's first fault when it is one: MS249E p. 126 and the error table). Servo from
        bit 12, limit switches from bits 0 and 2.

        Raises: NotReady (not connected), ConnectionLost, DeviceTimeout, ReplyError."""
        bits = self.status_register()
        if bits & STATUS_ERROR:
            self._read_error("status register error flag")
        return StageHealth(servo_on=bool(bits & STATUS_SERVO), fault=self._fault,
                           negative_limit=bool(bits & STATUS_NEGATIVE_LIMIT),
                           positive_limit=bool(bits & STATUS_POSITIVE_LIMIT))

    def _raise_pending_fault(self, what: str) -> None:
        """Before a motion command: a fault the controller latched since it was last asked
        (e.g. 1024 during a hold) is read now and raised, so that the command's own refusal
        (error 5) can never hide it."""
        if self._fault is None:
            self.health()
        if self._fault is not None:
            first = self._fault
            raise type(first)(f"{what} not sent: {first}", device=self.name, code=first.code,
                              vendor_text=first.vendor_text)

    @property
    def first_fault(self) -> DeviceError | None:
        """The first fault (a code of :data:`FAULT_CODES`) since the last successful
        ``recover()`` or reference, or None: a later error (e.g. error 5 for the next move)
        never replaces it."""
        return self._fault

    # ---------------------------------------------------------------- Stage interface

    def reference(self, timeout: float = 60.0) -> None:
        """Switch the servo (and reference mode) on, start the configured reference move
        (FRF/FNL/FPL) and wait on the rig clock until ``#7`` reports ready and ``FRF?`` = 1.

        Raises: DeviceTimeout after ``timeout`` s of rig time (the axis is stopped first),
        NotReady if the move ended without the axis being referenced (e.g. stopped), the
        mapped controller error, or a communication error.
        """
        if not self._query_value("SVO?", self.axis, _parse_bool):
            self._command(f"SVO {self.axis} 1", check=True)
        if not self._query_value("RON?", self.axis, _parse_bool):
            self._command(f"RON {self.axis} 1", check=True)
        self._command(f"{self.reference_method} {self.axis}", check=True)
        deadline = self._clock.now() + timeout
        while not self.ready():
            if self._clock.now() >= deadline:
                try:
                    self.stop()
                except DeviceError:
                    log.exception("%s: stop after reference timeout failed", self.name)
                raise DeviceTimeout(f"reference move ({self.reference_method}) did not finish "
                                    f"within {timeout} s; axis stopped", device=self.name)
            self._clock.sleep(self.poll_interval)
        context = f"during reference move {self.reference_method}"
        code = self._read_error(context)
        if code != 0:
            raise self._error(code, context)
        done = self._query_value("FRF?", self.axis, _parse_bool)
        self._referenced = done
        if not done:
            raise NotReady(f"reference move {self.reference_method} ended but the axis is not "
                           f"referenced", device=self.name)
        self._fault = None

    @property
    def referenced(self) -> bool:
        """True once the axis is referenced (queried live with ``FRF?``).

        Raises: NotReady when not connected, or a communication error."""
        self._referenced = self._query_value("FRF?", self.axis, _parse_bool)
        return self._referenced

    @property
    def travel_limits(self) -> tuple[float, float]:
        """Soft travel limits (min, max) in m, from ``TMN?``/``TMX?`` at connect."""
        return self._require_limits()

    @property
    def max_velocity(self) -> float:
        """Maximum velocity in m/s (``SPA? 1 0xA`` at connect, see :meth:`connect`)."""
        if self._vmax_mm is None:
            raise NotReady("not connected: maximum velocity unknown", device=self.name)
        return self._vmax_mm / 1000.0

    def set_velocity(self, v: float) -> None:
        """Send ``VEL`` (m/s → mm/s). Refused before sending unless 0 < v <= max_velocity.

        Raises: LimitExceeded (also for NaN/inf or a value that rounds to 0), the mapped
        controller error (with check_errors), communication errors."""
        if self._vmax_mm is None:
            raise NotReady("not connected", device=self.name)
        try:
            v_mm = round(float(v) * 1000.0, 6)
        except (TypeError, ValueError) as exc:
            raise LimitExceeded(f"velocity {v!r} is not a number", device=self.name) from exc
        if not (math.isfinite(v_mm) and 0.0 < v_mm <= self._vmax_mm):
            raise LimitExceeded(f"velocity {v!r} m/s outside (0, {self._vmax_mm / 1000.0}] m/s",
                                device=self.name)
        self._command(f"VEL {self.axis} {format_number(v_mm)}", check=self.check_errors)
        self._velocity = v_mm / 1000.0

    def move_to(self, position: float) -> None:
        """Start an absolute move with ``MOV`` (non-blocking), position in m.

        Raises: LimitExceeded before sending if outside ``travel_limits`` (or not finite);
        NotReady if the axis is known to be unreferenced, or the controller answers error 5
        (unreferenced / servo off) — unless an earlier fault (e.g. 1024) caused that: then
        that first fault's exception, whose message names both codes; the mapped
        controller error; communication errors."""
        lo_mm, hi_mm = self._require_limits_mm()
        try:
            c_mm = round(self.axis_sign * float(position) * 1000.0, 6)
        except (TypeError, ValueError) as exc:
            raise LimitExceeded(f"position {position!r} is not a number",
                                device=self.name) from exc
        if not (math.isfinite(c_mm) and lo_mm <= c_mm <= hi_mm):
            lo, hi = self.travel_limits
            raise LimitExceeded(f"target {position!r} m outside travel limits [{lo}, {hi}] m",
                                device=self.name)
        if not self._referenced and not self.check_errors:
            raise NotReady("axis not referenced: call reference() first", device=self.name)
        self._raise_pending_fault("MOV")
        self._command(f"MOV {self.axis} {format_number(c_mm)}", check=self.check_errors)
        self._target_mm = c_mm

    def position(self) -> float:
        """Measured position in m (``POS?``)."""
        return self.axis_sign * self._query_value("POS?", self.axis, parse_float) / 1000.0

    def is_moving(self) -> bool:
        """True while the axis moves (``#5``, cheap, usable during motion and referencing)."""
        mask = self._exchange(CTRL_MOTION, self._reader(self._parse_hex_reply), "#5")
        return bool(mask & self._axis_bit)

    def stop(self) -> None:
        """Immediate stop: ``#24`` written at once (even during another thread's exchange),
        confirmed by ``ERR?`` = 10. If that confirmation fails (no or a garbled reply) or
        the controller did not register ``#24``, ``STP`` is written too — straight away,
        without first resynchronising the line — and confirmed again.

        Raises: NotReady (not connected: nothing can be sent), ConnectionLost (port gone),
        DeviceTimeout / ReplyError if no stop could be confirmed (the stop bytes were
        nevertheless sent), the mapped error for an unexpected code after ``STP``. Never
        raises for error 10."""
        ser = self._ser
        if ser is None:
            raise NotReady("not connected", device=self.name)
        try:
            ser.write(CTRL_STOP)
        except _SERIAL_ERRORS as exc:
            with self._lock:
                self._lost()
            raise ConnectionLost(f"writing #24 failed: {exc}", device=self.name) from exc
        try:
            code = self._exchange(self._line("ERR?"), self._reader(self._parse_int_reply),
                                  "ERR? after #24")
        except (DeviceTimeout, ReplyError) as exc:
            log.warning("%s: #24 not confirmed (%s); sending STP", self.name, exc)
            code = None
        if code == STOPPED_BY_COMMAND or self._resync_code == STOPPED_BY_COMMAND:
            return
        if code is not None and code != 0:
            self._note(code, "ERR? after #24")
        self._write_now(self._line("STP"), "STP")
        self._confirm_stopped("STP")

    def halt(self) -> None:
        """Smooth stop with the configured deceleration: ``HLT 1`` is written at once — also
        when the line needs resynchronising (an LF first ends any partial line) — then
        confirmed with ``ERR?`` (10 or 0 expected and cleared).

        Raises: DeviceTimeout / ReplyError if the confirmation fails (``HLT`` was sent),
        the mapped error for any other code, NotReady / ConnectionLost."""
        self._write_now(self._line(f"HLT {self.axis}"), "HLT")
        self._confirm_stopped("HLT")

    def recover(self) -> None:
        """Bring the controller back from a fault to a state that can move, as MS249E
        documents: read (and so clear) the error; after a motion error (1024, servo
        switched off automatically) switch the servo on again with ``SVO 1 1``; after a
        limit switch (216) send ``CLR 1`` if the controller lists ``CLR`` in ``HLP?`` (the
        manual: "some controllers need CLR to resume operation"). Referencing is not
        repeated (it moves the stage).

        What was found and done is kept in :attr:`last_recovery`: ``{"first_error": code or
        0, "error_read": code, "actions": [...], "servo": bool, "referenced": bool,
        "can_move": bool}``. Clears :attr:`first_fault` when the axis can move again.
        Raises: NotReady (with the first error's code) if a ``MOV`` is still not allowed
        afterwards (e.g. the axis is not referenced: call ``reference()``); the mapped
        error if ``SVO``/``CLR`` is refused; communication errors."""
        try:
            code = self._read_error("recover")
        except DeviceError as exc:  # found (and so cleared) by a resynchronisation first
            if exc.code not in FAULT_CODES:
                raise
            code = exc.code
        first = self._fault
        causes = {c for c in (first.code if first is not None else None, code) if c}
        actions = [f"ERR? -> {code} ({error_text(code)})"]
        servo = self._query_value("SVO?", self.axis, _parse_bool)
        if not servo:
            self._command(f"SVO {self.axis} 1", check=True)
            servo = self._query_value("SVO?", self.axis, _parse_bool)
            actions.append(f"SVO {self.axis} 1 (the servo was off)")
        if LIMIT_SWITCH in causes and "CLR" in self._commands:
            self._command(f"CLR {self.axis}", check=True)
            actions.append(f"CLR {self.axis} (after limit switch error 216)")
        referenced = self.referenced
        ron, _ = self._probe("RON?", self.axis, _parse_bool)
        can_move = bool(servo and (referenced or ron is False))
        first_code = first.code if first is not None and first.code is not None else code
        self.last_recovery = {"first_error": first_code, "error_read": code,
                              "actions": actions, "servo": servo, "referenced": referenced,
                              "can_move": can_move}
        if not can_move:
            raise NotReady("recovered what the controller allows, but it cannot move yet: "
                           + ("the servo is off" if not servo else
                              "the axis is not referenced (call reference())"),
                           device=self.name, code=first_code or None,
                           vendor_text=error_text(first_code) if first_code else "")
        self._fault = None

    def wait_until_still(self, clock: Clock, timeout: float = 60.0, poll: float = 0.01) -> None:
        """Poll ``#5`` on ``clock`` until the move ends, then read ``ERR?``.

        Raises: DeviceTimeout after ``timeout`` s; MotionError (1024), LimitSwitchError (216)
        or another mapped error if the controller reports one when motion ends (error 10 is
        accepted), or the first fault latched during the move (read by :meth:`health`)."""
        super().wait_until_still(clock, timeout=timeout, poll=poll)
        self._raise_if_faulted("when the move ended")

    def _raise_if_faulted(self, context: str) -> None:
        """``ERR?``; raise its mapped error (10 accepted) or the latched first fault."""
        code = self._read_error(context)
        if code not in (0, STOPPED_BY_COMMAND):
            raise self._error(code, context)
        if self._fault is not None:
            raise self._error(self._fault.code or 0, context)

    # ---------------------------------------------------------------- more of the controller

    def on_target(self) -> bool:
        """``ONT?``: True once the axis has settled on its target."""
        return self._query_value("ONT?", self.axis, _parse_bool)

    def wait_on_target(self, timeout: float = 60.0) -> None:
        """Poll ``ONT?`` on the rig clock until on target, then check that the target is the
        one commanded: a stop (a limit switch, a fault, a stop command) sets the controller's
        target to where the axis stopped, so "on target" alone does not mean "arrived".

        Raises: DeviceTimeout after ``timeout`` s; the controller's error or the latched first
        fault (e.g. LimitSwitchError 216 after a stop short of the target); NotReady when the
        axis settled away from the last commanded target without a fault (it was stopped)."""
        deadline = self._clock.now() + timeout
        while not self.on_target():
            if self._clock.now() >= deadline:
                raise DeviceTimeout(f"not on target within {timeout} s", device=self.name)
            self._clock.sleep(self.poll_interval)
        self._raise_if_faulted("on target")
        if self._target_mm is not None:
            target = self._query_value("MOV?", self.axis, parse_float)
            if abs(target - self._target_mm) > 1e-6:
                raise NotReady(f"settled at {target:g} mm, not at the commanded target "
                               f"{self._target_mm:g} mm: the move was stopped",
                               device=self.name)

    def ready(self) -> bool:
        """``#7``: True when the controller is ready, False while busy (e.g. referencing)."""
        return self._exchange(CTRL_READY, self._reader(parse_ready), "#7")

    def status_register(self) -> int:
        """``#4``: the status register (bit 0 negative limit, 1 reference switch, 2 positive
        limit, 8 error, 12 servo on, 13 in motion, 14 referencing, 15 on target)."""
        return self._exchange(CTRL_STATUS, self._reader(self._parse_hex_reply), "#4")

    def error_code(self) -> int:
        """``ERR?``: the controller's last error code (reading clears it; a fault code is
        remembered as :attr:`first_fault`)."""
        return self._read_error("ERR?")

    def velocity(self) -> float:
        """``VEL?``: the closed-loop velocity in m/s (always positive)."""
        return self._query_value("VEL?", self.axis, parse_float) / 1000.0

    def query(self, command: str) -> list[str]:
        """Send any GCS query line (e.g. ``"HLP?"``) followed by ``ERR?``; return the reply
        lines (address prefix and terminators removed).

        Raises: the mapped error (e.g. ReplyError code 2) if the controller refuses the
        query — it then sends no reply, and the line stays in sync; DeviceTimeout if nothing
        answers; ValueError for CR/LF in ``command``."""
        lines, reason = self._probe(command, None, _lines, strict=True)
        if lines is None:  # pragma: no cover - strict probes raise instead
            raise ReplyError(f"{command}: {reason}", device=self.name)
        return lines

    def command(self, command: str) -> None:
        """Send any GCS command line without reply; with ``check_errors`` then ``ERR?`` and
        raise the mapped error. ValueError for CR/LF in ``command``."""
        self._command(command, check=self.check_errors)

    # ---------------------------------------------------------------- data recorder

    @property
    def recorder_available(self) -> bool:
        """True when the controller listed the data recorder (``DRR?``, ``DRC``, ``DRT``,
        ``RTR``, ``DRL?``) in ``HLP?`` at connect."""
        return {"DRR?", "DRC", "DRT", "RTR", "DRL?"} <= self._commands

    def arm_recorder(self, duration: float, options: tuple[int, ...] = (
            gcs_recording.COMMANDED_POSITION, gcs_recording.CURRENT_POSITION,
            gcs_recording.POSITION_ERROR)) -> float:
        """Have the controller record ``options`` (record tables 1.., axis 1) at its own
        rate, starting with the next command that changes the target (``move_to``), for at
        least ``duration`` s: ``RTR`` (the smallest rate whose 1024 points cover it),
        ``DRC`` per table, ``DRT 0 1``. Returns the s between two points.

        Raises: NotReady when the controller has no data recorder, ValueError for a bad
        duration or more options than tables, the mapped controller error."""
        if not self.recorder_available:
            raise NotReady("the controller lists no data recorder (DRR?, DRC, DRT, RTR) in "
                           "HLP?", device=self.name)
        if not 1 <= len(options) <= 4:
            raise ValueError(f"1 to 4 record options (tables), got {options!r}")
        rate = gcs_recording.record_rate(duration)
        self._command(f"RTR {rate}", check=True)
        for table, option in enumerate(options, start=1):
            self._command(f"DRC {table} {self.axis} {int(option)}", check=True)
        self._command(f"DRT 0 {gcs_recording.TRIGGER_ON_MOVE} 0", check=True)
        self._recording = tuple(int(o) for o in options)
        return rate * gcs_recording.SERVO_CYCLE

    def recorded_points(self) -> int:
        """``DRL? 1``: points recorded since the trigger."""
        return int(self._query_value("DRL?", "1", parse_int))

    def read_recording(self, block: int = 128) -> gcs_recording.Recording:
        """Read what the recorder armed with :meth:`arm_recorder` holds (``DRR?`` in blocks
        of ``block`` points, each one exchange within ``timeout``). Raises NotReady when not
        armed, ReplyError for a malformed reply, the mapped controller error."""
        options = self._recording
        if not options:
            raise NotReady("the data recorder was not armed (arm_recorder)", device=self.name)
        total = self.recorded_points()
        tables = " ".join(str(i) for i in range(1, len(options) + 1))
        chunks, dt = [], None
        for start in range(1, total + 1, block):
            count = min(block, total - start + 1)
            header, data = gcs_recording.parse_drr(
                self.query(f"DRR? {start} {count} {tables}"), len(options))
            dt = gcs_recording.sample_time_of(header)
            chunks.append(data)
        values = np.concatenate(chunks) if chunks else np.empty((0, len(options)))
        out = {}
        for j, option in enumerate(options):
            column = values[:, j]
            if option in gcs_recording.LENGTH_OPTIONS:
                column = self.axis_sign * column / 1000.0
            out[option] = column
        return gcs_recording.Recording(dt if dt is not None else 0.0, out)

    # ---------------------------------------------------------------- internals

    def _line(self, command: str) -> bytes:
        if "\n" in command or "\r" in command:
            raise ValueError(f"a GCS command line must not contain CR or LF: {command!r}")
        return (self._line_prefix + command + "\n").encode("cp1252")

    def _note(self, code: int, context: str) -> None:
        """Record a non-zero controller code; latch the first fault code."""
        if code == 0:
            return
        self.errors_seen.append((code, error_text(code), context))
        if code in FAULT_CODES and self._fault is None:
            self._fault = error_for_code(code, device=self.name, context=context)
            log.warning("%s", self._fault)

    def _error(self, code: int, context: str) -> DeviceError:
        """The exception for ``code`` seen at ``context``: that of the first fault of this
        motion if one is latched and ``code`` is not it (the later code is a consequence,
        e.g. 5 after 1024), else the mapped error. ``code`` must have been noted."""
        first = self._fault
        if first is None or first.code == code:
            return error_for_code(code, device=self.name, context=context)
        exc = type(first)(f"{context}: controller reports error {code} ({error_text(code)}) "
                          f"after an earlier fault; the first error of this motion",
                          device=self.name, code=first.code, vendor_text=first.vendor_text)
        exc.later_code = code  # type: ignore[attr-defined]
        return exc

    def _read_error(self, context: str) -> int:
        code = self._exchange(self._line("ERR?"), self._reader(self._parse_int_reply), "ERR?")
        self._note(code, context)
        return code

    def _command(self, command: str, *, check: bool) -> None:
        if not check:
            self._exchange(self._line(command), None, command)
            return
        code = self._exchange(self._line(command) + self._line("ERR?"),
                              self._reader(self._parse_int_reply), command)
        if code != 0:
            self._note(code, command)
            raise self._error(code, command)

    def _confirm_stopped(self, what: str) -> None:
        code = self._exchange(self._line("ERR?"), self._reader(self._parse_int_reply),
                              f"ERR? after {what}")
        if code in (0, STOPPED_BY_COMMAND):
            return
        self._note(code, what)
        raise self._error(code, what)

    def _write_now(self, payload: bytes, what: str) -> None:
        """Write ``payload`` under the lock without resynchronising first (for HLT/STP on a
        degraded line); an LF first ends a partial line the controller may hold."""
        with self._lock:
            ser = self._ser
            if ser is None:
                raise NotReady(f"not connected (cannot send {what})", device=self.name)
            with self._port_errors(what):
                ser.write((b"\n" if self._resync_needed else b"") + payload)
            self.stats["exchanges"] += 1

    def _probe(self, command: str, key: str | None, parse: Callable[[Any], T], *,
               strict: bool = False) -> tuple[T | None, str | None]:
        """Send ``command [key]`` + ``ERR?``: (value, None) if answered, else (None, reason).

        A controller that does not know the query (or its argument) sends no reply to it,
        only to ``ERR?``: a bare integer where the query's reply was due is that code. With
        ``strict`` the refusal is raised as the mapped error. A timeout or a malformed reply
        is reported as a reason (the next exchange resynchronises), or raised with
        ``strict``."""
        line = command if key is None else f"{command} {key}"

        def read(ser: Any, deadline: float, what: str) -> tuple[T | None, int]:
            lines = decode_reply(self._read_reply(ser, deadline, what), self._prefix)
            if len(lines) == 1 and INT_RE.fullmatch(lines[0].strip()):
                return None, int(lines[0])       # the ERR? reply: the query was refused
            text = lines if parse is _lines else single_line(lines)
            value = parse(text if key is None else parse_keyed(text, key))  # type: ignore[arg-type]
            code = self._parse_int_reply(self._read_reply(ser, deadline, what))
            return value, code

        try:
            value, code = self._exchange(self._line(line) + self._line("ERR?"), read, line)
        except DeviceTimeout as exc:
            if strict:
                raise
            return None, f"no reply within {self.timeout} s ({exc})"
        except ReplyError as exc:  # the next exchange resynchronises
            if strict:
                raise
            return None, f"unexpected reply ({exc})"
        if value is None:
            self._note(code, line)
            if strict:
                raise self._error(code, line)
            return None, f"error {code} ({error_text(code)})"
        if code != 0:
            self._note(code, line)
            log.warning("%s: %s answered, then ERR? reported %d (%s)", self.name, line, code,
                        error_text(code))
        return value, None

    def _query_value(self, mnemonic: str, key: str | None, parse: Callable[[str], T]) -> T:
        command = mnemonic if key is None else f"{mnemonic} {key}"

        def _parse(raw: bytes) -> T:
            line = single_line(decode_reply(raw, self._prefix))
            return parse(line if key is None else parse_keyed(line, key))

        return self._exchange(self._line(command), self._reader(_parse), command)

    def _reader(self, parse: Callable[[bytes], T]) -> Callable[[Any, float, str], T]:
        """A reply reader for :meth:`_exchange`: one complete reply, parsed."""
        return lambda ser, deadline, what: parse(self._read_reply(ser, deadline, what))

    def _parse_int_reply(self, raw: bytes) -> int:
        return parse_int(single_line(decode_reply(raw, self._prefix)))

    @staticmethod
    def _parse_hex_reply(raw: bytes) -> int:
        return parse_hex(single_line(decode_reply(raw)))

    def _require_limits_mm(self) -> tuple[float, float]:
        if self._limits_mm is None:
            raise NotReady("not connected: travel limits unknown", device=self.name)
        return self._limits_mm

    def _require_limits(self) -> tuple[float, float]:
        lo_mm, hi_mm = self._require_limits_mm()
        a, b = self.axis_sign * lo_mm / 1000.0, self.axis_sign * hi_mm / 1000.0
        return (min(a, b), max(a, b))

    def _exchange(self, payload: bytes, read: Callable[[Any, float, str], T] | None,
                  what: str) -> T:
        """One command/reply exchange under the lock, within ``timeout`` s (wall time).

        ``read(ser, deadline, what)`` reads and parses the reply; None: no reply expected.
        """
        deadline = time.monotonic() + self.timeout
        with self._lock:
            ser = self._ser
            if ser is None:
                raise NotReady(f"not connected (cannot send {what})", device=self.name)
            self._resync_code = None
            try:
                with self._port_errors(what):
                    if self._resync_needed:
                        self._resync(ser, deadline)
                    if self._rx or ser.in_waiting:
                        self._discard_input(ser)
                    ser.write(payload)
                    self.stats["exchanges"] += 1
                    if read is None:
                        return None  # type: ignore[return-value]
                    return read(ser, deadline, what)
            except ReplyError as exc:
                self._resync_needed = True
                if exc.device:
                    raise
                raise ReplyError(f"{what}: {exc}", device=self.name) from exc
            except DeviceTimeout:
                self._resync_needed = True
                raise

    @contextmanager
    def _port_errors(self, what: str) -> Iterator[None]:
        """Serial-port failures inside the block as device errors: a write timeout is a
        DeviceTimeout (the line is resynchronised before the next exchange), any other port
        error a ConnectionLost (the port is given up)."""
        try:
            yield
        except serial.SerialTimeoutException as exc:
            self._resync_needed = True
            raise DeviceTimeout(f"{what}: write timed out after {self.write_timeout} s",
                                device=self.name) from exc
        except _SERIAL_ERRORS as exc:
            self._lost()
            raise ConnectionLost(f"{what}: serial port {self.port!r} failed: {exc}",
                                 device=self.name) from exc

    def _read_reply(self, ser: Any, deadline: float, what: str) -> bytes:
        rx = self._rx
        while True:
            end = find_reply_end(rx)
            if end >= 0:
                raw = bytes(rx[:end])
                del rx[:end]
                return raw
            if len(rx) > MAX_REPLY_BYTES:
                rx.clear()
                raise ReplyError(f"{what}: reply longer than {MAX_REPLY_BYTES} bytes",
                                    device=self.name)
            n = ser.in_waiting
            if n > 0:  # what has arrived is always taken, even after the deadline
                rx += ser.read(n)
                continue
            if time.monotonic() >= deadline:
                got = bytes(rx[:40])
                raise DeviceTimeout(f"no complete reply to {what} within {self.timeout} s"
                                    + (f" (received {got!r})" if got else ""), device=self.name)
            chunk = ser.read(1)  # waits at most the read slice (<= 50 ms)
            if chunk:
                rx += chunk

    def _read_idn(self, ser: Any, deadline: float, what: str) -> str:
        """Read replies until one shaped like an ``*IDN?`` reply; earlier ones are stale."""
        while True:
            raw = self._read_reply(ser, deadline, what)
            try:
                line = decode_reply(raw, self._prefix)[-1]
            except ReplyError:
                self.stats["discarded_bytes"] += len(raw)
                continue
            if looks_like_idn(line):
                return line
            self.stats["discarded_bytes"] += len(raw)

    def _resync(self, ser: Any, deadline: float) -> None:
        """After a timeout or a bad reply: flush, ``*IDN?`` (discarding stale replies until
        the identity arrives; it must be the device first connected), then ``ERR?``.
        Raises WrongDevice for another device, the mapped error for a fault code."""
        self.stats["resyncs"] += 1
        ser.reset_input_buffer()
        self._rx.clear()
        ser.write(self._line("*IDN?"))
        fields = [f.strip() for f in self._read_idn(ser, deadline, "*IDN? (resync)").split(",")]
        if len(fields) > 2:
            self._verify_same_device(fields[1], fields[2])
        ser.write(self._line("ERR?"))
        while True:  # identities still arriving are stale answers to earlier resyncs
            raw = self._read_reply(ser, deadline, "ERR? (resynchronisation)")
            lines = decode_reply(raw, self._prefix)
            if not looks_like_idn(lines[-1]):
                break
            self.stats["discarded_bytes"] += len(raw)
        code = parse_int(single_line(lines))
        self._resync_needed = False
        self._resync_code = code
        context = "found while resynchronising"
        self._note(code, context)
        if code in FAULT_CODES:
            raise self._error(code, context)
        if code != 0:
            log.warning("%s: controller error %d (%s) %s", self.name, code, error_text(code),
                        context)

    def _discard_input(self, ser: Any) -> None:
        n = len(self._rx) + ser.in_waiting
        self._rx.clear()
        ser.reset_input_buffer()
        self.stats["discarded_bytes"] += n
        log.debug("%s: discarded %d unsolicited bytes", self.name, n)

    def _lost(self) -> None:
        """The port failed: close it; the device is disconnected until ``connect``."""
        self._close_port()

    def _close_port(self) -> None:
        ser, self._ser = self._ser, None
        self._rx.clear()
        if ser is not None:
            try:
                ser.close()
            except Exception:  # noqa: BLE001 - closing a vanished port may fail; it is closed
                pass


def _lines(lines: list[str]) -> list[str]:
    """Identity parse for multi-line replies (used with :meth:`C863Stage._probe`)."""
    return list(lines)


def _mnemonics(help_lines: list[str]) -> list[str]:
    """Command mnemonics from ``HLP?`` lines (``"MOV Set Target Position"`` → ``"MOV"``)."""
    out = []
    for line in help_lines:
        text = line.strip()
        if not text or text.endswith(":") or text.lower() == "end of help":
            continue  # the heading ("The following commands are valid:") and the end line
        out.append(text.split()[0])
    return out


def _parse_bool(text: str) -> bool:
    value = parse_int(text)
    if value not in (0, 1):
        raise ReplyError(f"expected 0 or 1, got {text[:80]!r}")
    return value == 1


_SETTINGS = ("port", "baudrate", "rtscts", "timeout", "address", "axis", "axis_sign",
             "reference_method", "check_errors", "poll_interval", "exclusive")


#: what the C-863 driver's rig-file settings are (also the emulated controller's)
DRIVER_SETTINGS: dict[str, Setting] = {
    "baudrate": Setting(kinds.whole(1), "serial baud rate (115200)"),
    "rtscts": Setting(kinds.boolean, "hardware handshake"),
    "timeout": Setting(kinds.positive("time"), "reply timeout, s"),
    "address": Setting(kinds.whole(1, 16), "daisy-chain device number 1..16"),
    "axis": Setting(kinds.text, "axis identifier ('1')"),
    "axis_sign": Setting(kinds.choice(1, -1), "+1: controller counts into the packing, -1: away"),
    "reference_method": Setting(kinds.choice("FRF", "FNL", "FPL"), "homing: FRF, FNL or FPL"),
    "check_errors": Setting(kinds.boolean, "query ERR? after commands"),
    "poll_interval": Setting(kinds.positive("time"), "motion poll interval, s"),
    "exclusive": Setting(kinds.boolean, "open the port exclusively"),
}


#: rig-file settings of the ``pi_c863`` back-end
SETTINGS: dict[str, Setting] = {
    "port": Setting(kinds.text, "serial port or pyserial URL ('/dev/ttyUSB0', 'COM3', "
                           "'socket://host:port')", required=True),
    **DRIVER_SETTINGS,
}


def build(name: str, settings: dict[str, Any], ctx: RigContext) -> C863Stage:
    """Rig builder: a ``C863Stage`` on the rig clock from a ``[devices.stage]`` table.

    Settings (all but ``port`` optional): port, baudrate, rtscts, timeout (s), address,
    axis, axis_sign, reference_method, check_errors, poll_interval (s), exclusive.
    Raises: TypeError for unknown keys (the rig reports file and key), RigConfigError for
    bad values.
    """
    unknown = sorted(set(settings) - set(_SETTINGS))
    if unknown:
        raise TypeError(f"unknown setting(s) {', '.join(unknown)} for pi_c863 "
                        f"(known: {', '.join(_SETTINGS)})")
    if "port" not in settings:
        raise TypeError("pi_c863 needs a 'port' setting (e.g. port = \"/dev/ttyUSB0\")")
    try:
        return C863Stage(name, clock=ctx.clock, **settings)
    except ValueError as exc:
        raise RigConfigError(f"{ctx.source}: [devices.{name}] {exc}") from exc


__all__ = ["C863Stage", "MotionError", "LimitSwitchError", "build", "error_for_code",
           "find_reply_end", "decode_reply", "parse_float", "parse_int", "parse_hex",
           "parse_keyed", "parse_ready", "format_number"]
