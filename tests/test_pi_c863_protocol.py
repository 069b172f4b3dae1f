"""Protocol-level tests of drivers.pi_c863: the exact bytes each operation sends and how the
reply is parsed, against a scripted fake serial port (in the spirit of PyMeasure's
``expected_protocol``; no hardware, no pty)."""
from __future__ import annotations

import threading
import time

import pytest
import serial

from drivers.clock import VirtualClock
from drivers.errors import (
    ConnectionLost,
    DeviceError,
    DeviceTimeout,
    LimitExceeded,
    NotReady,
    ReplyError,
)
from drivers.pi_c863 import (
    C863Stage,
    MotionError,
    build,
    decode_reply,
    error_for_code,
    find_reply_end,
    format_number,
    parse_float,
    parse_keyed,
)

IDN = b"(c)2024 Physik Instrumente (PI) GmbH & Co. KG, C-863.11, 0123456789, 01.100\n"


class ScriptedSerial:
    """A fake pyserial port that plays a script of exchanges.

    ``script`` is a list of ``(expected, reply)``: once the bytes written so far (across any
    number of ``write`` calls) equal ``expected``, ``reply`` (bytes, None for no reply, or an
    exception to raise from ``write``) becomes readable. Any byte that deviates from the
    script fails the test at once. ``chunk`` limits how many bytes one ``read`` returns
    (``in_waiting`` then reports 0, so the driver must reassemble). ``read`` on an empty
    buffer waits ``timeout`` like a real port and returns b"".
    """

    def __init__(self, script=(), *, chunk: int | None = None):
        self.script = list(script)
        self.written = bytearray()
        self._pending = bytearray()
        self._rx = bytearray()
        self.is_open = True
        self.timeout = 0.01
        self.chunk = chunk
        self.port = None
        self.kwargs: dict = {}
        self.input_resets = 0
        self.read_error: BaseException | None = None

    # factory for C863Stage(serial_factory=...)
    def __call__(self, port, **kwargs):
        self.port = port
        self.kwargs = kwargs
        self.timeout = kwargs.get("timeout", self.timeout)
        self.is_open = True
        return self

    def expect(self, *entries):
        self.script.extend(entries)

    def write(self, data: bytes) -> int:
        if not self.is_open:
            raise serial.PortNotOpenError()
        data = bytes(data)
        assert b"\r" not in data, f"driver sent a CR: {data!r}"
        self.written += data
        self._pending += data
        while self._pending:
            assert self.script, f"unexpected write {bytes(self._pending)!r} (script exhausted)"
            expected, reply = self.script[0]
            n = min(len(self._pending), len(expected))
            assert bytes(self._pending[:n]) == expected[:n], (
                f"driver wrote {bytes(self._pending)!r}, script expects {expected!r}")
            if len(self._pending) < len(expected):
                break
            del self._pending[:len(expected)]
            self.script.pop(0)
            if isinstance(reply, BaseException):
                raise reply
            if reply:
                self._rx += reply
        return len(data)

    def read(self, size: int = 1) -> bytes:
        if self.read_error is not None:
            raise self.read_error
        if not self._rx:
            time.sleep(self.timeout)
            return b""
        n = min(size, self.chunk) if self.chunk else size
        out = bytes(self._rx[:n])
        del self._rx[:n]
        return out

    @property
    def in_waiting(self) -> int:
        return 0 if self.chunk else len(self._rx)

    def reset_input_buffer(self) -> None:
        self.input_resets += 1
        self._rx.clear()

    def reset_output_buffer(self) -> None:
        pass

    def close(self) -> None:
        self.is_open = False

    def feed(self, data: bytes) -> None:
        """Bytes arriving unasked (stale replies)."""
        self._rx += data

    def assert_done(self) -> None:
        assert not self.script, f"script not finished, next: {self.script[0]!r}"
        assert not self._pending, f"unmatched bytes {bytes(self._pending)!r}"


HELP = b"The following commands are valid: \nMOV Set Target Position \nend of help\n"
#: the status register (#4) the driver reads before a move: servo on, no error flag
STATUS_OK = (b"\x04", b"0x1000\n")
#: the last bytes ``connect`` writes (tests check that nothing was sent after it)
CONNECT_END = b"VER?\nERR?\n"


def probe(p: bytes, r: bytes, query: bytes, reply: bytes | None, code: bytes = b"0"):
    """One optional/mandatory query of ``connect``: the query and ``ERR?`` in one write; a
    refused query (reply None) is answered only by ``ERR?`` with its code."""
    answer = (r + reply if reply is not None else b"") + r + code + b"\n"
    return (p + query + b"\n" + p + b"ERR?\n", answer)


def connect_script(p: bytes = b"", r: bytes = b"", *, tmn=b"0.0000", tmx=b"50.0000",
                   vmax=b"10.0000", servo=b"1", ref=b"1", idn=IDN, help=HELP, **refused):
    """The exchanges of ``connect``: p is the command prefix, r the reply prefix. A keyword
    such as ``RON=b"2"`` makes that query refused with that error code."""
    queries = [(b"CSV?", b"2.0\n"), (b"TMN? 1", b"1=" + tmn + b"\n"),
               (b"TMX? 1", b"1=" + tmx + b"\n"), (b"SPA? 1 0xA", b"1 0xA=" + vmax + b"\n"),
               (b"SVO? 1", b"1=" + servo + b"\n"), (b"ACC? 1", b"1=50.0000\n"),
               (b"DEC? 1", b"1=50.0000\n"), (b"FRF? 1", b"1=" + ref + b"\n"),
               (b"RON? 1", b"1=1\n"), (b"LIM? 1", b"1=1\n"), (b"TRS? 1", b"1=1\n"),
               (b"HLP?", help), (b"VER?", b"FW_ARM: V01.100\n")]
    script = [(p + b"*IDN?\n", r + idn), (p + b"ERR?\n", r + b"0\n")]
    for query, reply in queries:
        code = refused.get(query.split(b" ")[0].decode().rstrip("?"))
        script.append(probe(p, r, query, None if code else reply, code or b"0"))
    return script


def make_stage(fake: ScriptedSerial, connect: bool = True, **kwargs) -> C863Stage:
    kwargs.setdefault("timeout", 0.2)
    kwargs.setdefault("clock", VirtualClock())
    stage = C863Stage("z", port="/dev/fake", serial_factory=fake, **kwargs)
    if connect:
        if not fake.script:
            fake.expect(*connect_script())
        stage.connect()
    return stage


@pytest.fixture
def fake():
    return ScriptedSerial()


@pytest.fixture
def stage(fake):
    """A connected stage (referenced, servo on, travel 0..50 mm, vmax 10 mm/s)."""
    s = make_stage(fake)
    fake.assert_done()
    return s


# ----------------------------------------------------------------------------- connect

def test_connect_sends_exact_sequence_and_reads_limits(fake):
    fake.expect(*connect_script(servo=b"0", ref=b"0"))
    stage = make_stage(fake, connect=False)
    info = stage.connect()
    fake.assert_done()
    assert fake.port == "/dev/fake"
    assert fake.kwargs["baudrate"] == 115200 and fake.kwargs["rtscts"] is False
    assert (fake.kwargs["bytesize"], fake.kwargs["parity"], fake.kwargs["stopbits"]) == (8, "N", 1)
    assert fake.input_resets >= 1  # flushed before *IDN?
    assert info.model == "C-863.11" and info.serial == "0123456789" and info.firmware == "01.100"
    assert info.extra["gcs_version"] == 2.0
    assert info.extra["servo"] is False and info.extra["referenced"] is False
    assert stage.travel_limits == (0.0, 0.05)
    assert stage.max_velocity == pytest.approx(0.01)
    assert stage.connected


def test_settings_reach_the_port(fake):
    fake.expect(*connect_script())
    make_stage(fake, baudrate=38400, rtscts=True, timeout=0.3)
    assert fake.kwargs["baudrate"] == 38400 and fake.kwargs["rtscts"] is True
    # a write may block for the reply timeout, but never less than a second (pyserial counts
    # a descheduled process's time against it)
    assert fake.kwargs["write_timeout"] == 1.0
    fake.expect(*connect_script())
    make_stage(fake, timeout=2.5)
    assert fake.kwargs["write_timeout"] == 2.5


def test_negative_axis_sign_maps_limits(fake):
    fake.expect(*connect_script(tmn=b"-5.0", tmx=b"45.0"))
    stage = make_stage(fake, axis_sign=-1)
    assert stage.travel_limits == (-0.045, 0.005)


def test_connect_rejects_another_controller(fake):
    fake.expect((b"*IDN?\n", b"(c)2020 Physik Instrumente (PI), C-884.4DC, 118, 2.0\n"))
    stage = make_stage(fake, connect=False)
    with pytest.raises(ReplyError, match="not a C-863"):
        stage.connect()
    assert not stage.connected and not fake.is_open


def test_connect_rejects_gcs_1(fake):
    fake.expect(*connect_script()[:2], probe(b"", b"", b"CSV?", b"1.0\n"))
    stage = make_stage(fake, connect=False)
    with pytest.raises(ReplyError, match="GCS version"):
        stage.connect()
    assert not stage.connected


def test_connect_skips_stale_replies_before_identity(fake):
    script = connect_script()
    script[0] = (b"*IDN?\n", b"1=3.2500\n" + b"0 \n1\n" + IDN)
    fake.expect(*script)
    stage = make_stage(fake, connect=False)
    assert stage.connect().model == "C-863.11"
    fake.assert_done()


def test_connect_clears_pending_error(fake):
    script = connect_script()
    script[1] = (b"ERR?\n", b"10\n")
    fake.expect(*script)
    info = make_stage(fake).info
    assert info.extra["error_at_connect"] == 10


def test_connect_fails_cleanly_when_port_cannot_open():
    def factory(port, **kw):
        raise serial.SerialException(f"[Errno 2] could not open port {port}")

    stage = C863Stage(port="/dev/nothing", serial_factory=factory)
    with pytest.raises(ConnectionLost, match="cannot open"):
        stage.connect()
    assert not stage.connected


# ----------------------------------------------------------------------------- queries

@pytest.mark.parametrize("reply, expected", [
    (b"1=12.5\n", 0.0125),
    (b"1=+0012.5000\n", 0.0125),     # sign and zero padding
    (b"\x001=12.5\n", 0.0125),       # leading NUL stripped
    (b"1=-0.25\n", -0.00025),
    (b"1=7\n", 0.007),
])
def test_position_query(stage, fake, reply, expected):
    fake.expect((b"POS? 1\n", reply))
    assert stage.position() == pytest.approx(expected, abs=1e-15)
    fake.assert_done()


def test_position_with_negative_axis_sign(fake):
    fake.expect(*connect_script(), (b"POS? 1\n", b"1=12.5\n"))
    stage = make_stage(fake, axis_sign=-1)
    assert stage.position() == pytest.approx(-0.0125)


@pytest.mark.parametrize("reply", [
    b"1=abc\n", b"2=12.5\n", b"12.5\n", b"1=nan\n", b"1=1_0\n", b"1=12.5 \n1=3\n",
    b"1=\xff\x81\n", b"1=12\x1b.5\n", b"1=0x10\n", b"1=\n",
])
def test_garbled_position_reply_is_a_protocol_error(stage, fake, reply):
    fake.expect((b"POS? 1\n", reply))
    with pytest.raises(ReplyError) as info:
        stage.position()
    assert info.value.device == "z"


def test_reply_already_waiting_is_taken_even_after_the_deadline(stage, fake, monkeypatch):
    """A caller preempted past its deadline must not time out on a reply that has arrived."""
    fake.expect((b"POS? 1\n", b"1=12.5\n"))
    real = time.monotonic
    monkeypatch.setattr("drivers.pi_c863.time.monotonic",
                        lambda: real() + 10.0 if fake.written.endswith(b"POS? 1\n") else real())
    assert stage.position() == pytest.approx(0.0125)


def test_reply_reassembled_from_single_bytes():
    fake = ScriptedSerial(chunk=1)
    fake.expect(*connect_script(), (b"POS? 1\n", b"1=33.1234\n"))
    stage = make_stage(fake)
    assert stage.position() == pytest.approx(0.0331234)


def test_multi_line_reply(stage, fake):
    fake.expect((b"HLP?\nERR?\n",
                 b"The following commands are available: \n#5 motion \nERR? error\n0\n"))
    assert stage.query("HLP?") == ["The following commands are available:", "#5 motion",
                                   "ERR? error"]
    fake.expect((b"HLP?\nERR?\n", b"\x00first \nsecond\n0\n"))
    assert stage.query("HLP?") == ["first", "second"]
    fake.expect((b"HPA?\nERR?\n", b"x: \n0x1=\t0\t1\tINT\tServo\tP term\n0\n"))
    assert stage.query("HPA?") == ["x:", "0x1=\t0\t1\tINT\tServo\tP term"]  # TABs kept
    fake.assert_done()


def test_query_refused_by_the_controller_is_its_error_not_a_timeout(stage, fake):
    """An unknown query gets no reply; the ERR? sent behind it answers 2 at once."""
    fake.expect((b"XYZ?\nERR?\n", b"2\n"), (b"POS? 1\n", b"1=1\n"))
    with pytest.raises(ReplyError) as info:
        stage.query("XYZ?")
    assert info.value.code == 2 and info.value.vendor_text == "Unknown command"
    assert stage.position() == pytest.approx(0.001)   # in sync: no resynchronisation
    assert stage.stats["resyncs"] == 0
    fake.assert_done()


def test_trailing_space_on_last_line_times_out(stage, fake):
    """A reply whose last line ends with a space never completes (documented pitfall)."""
    fake.expect((b"POS? 1\n", b"1=12.5 \n"))
    with pytest.raises(DeviceTimeout, match="no complete reply"):
        stage.position()


def test_motion_ready_and_status_control_bytes(stage, fake):
    fake.expect((b"\x05", b"1\n"), (b"\x05", b"0\n"), (b"\x05", b"0x1\n"),
                (b"\x07", b"\xb0\n"), (b"\x07", b"\xb1\n"), (b"\x04", b"0x9005\n"))
    assert stage.is_moving() is True
    assert stage.is_moving() is False
    assert stage.is_moving() is True
    assert stage.ready() is False
    assert stage.ready() is True
    assert stage.status_register() == 0x9005
    fake.assert_done()


@pytest.mark.parametrize("reply", [b"\xb2\n", b"1\n", b"\xb1\xb1\n"])
def test_bad_ready_reply(stage, fake, reply):
    fake.expect((b"\x07", reply))
    with pytest.raises(ReplyError):
        stage.ready()


def test_on_target_and_velocity_queries(stage, fake):
    fake.expect((b"ONT? 1\n", b"1=1\n"), (b"ONT? 1\n", b"1=0\n"), (b"VEL? 1\n", b"1=2.5\n"))
    assert stage.on_target() is True
    assert stage.on_target() is False
    assert stage.velocity() == pytest.approx(0.0025)


def test_wait_on_target_polls_ont_on_the_rig_clock(fake):
    clock = VirtualClock()
    fake.expect(*connect_script())
    stage = make_stage(fake, clock=clock, poll_interval=0.25)
    fake.expect((b"ONT? 1\n", b"1=0\n"), (b"ONT? 1\n", b"1=0\n"), (b"ONT? 1\n", b"1=1\n"),
                (b"ERR?\n", b"0\n"))
    stage.wait_on_target(timeout=5)
    assert clock.now() == 0.5
    fake.expect(*[(b"ONT? 1\n", b"1=0\n")] * 5)
    with pytest.raises(DeviceTimeout):
        stage.wait_on_target(timeout=1.0)
    fake.assert_done()


def test_referenced_is_queried_live(stage, fake):
    fake.expect((b"FRF? 1\n", b"1=0\n"), (b"FRF? 1\n", b"1=1\n"))
    assert stage.referenced is False
    assert stage.referenced is True


# ----------------------------------------------------------------------------- address

def test_daisy_chain_address_prefix():
    fake = ScriptedSerial()
    fake.expect(*connect_script(b"3 ", b"0 3 "),
                (b"3 POS? 1\n", b"0 3 1=1.5\n"),
                STATUS_OK,                          # control bytes are not addressed
                (b"3 MOV 1 2.5\n3 ERR?\n", b"0 3 0\n"),
                (b"3 HLP?\n3 ERR?\n", b"0 3 a \nb\n0 3 0\n"),  # prefix: first line only
                (b"\x05", b"0\n"),                  # control bytes are not addressed
                (b"\x183 ERR?\n", b"0 3 10\n"))
    stage = make_stage(fake, address=3)
    assert stage.position() == pytest.approx(0.0015)
    stage.move_to(0.0025)
    assert stage.query("HLP?") == ["a", "b"]
    assert stage.is_moving() is False
    stage.stop()
    fake.assert_done()


def test_wrong_or_missing_prefix_is_a_protocol_error():
    fake = ScriptedSerial()
    fake.expect(*connect_script(b"3 ", b"0 3 "), (b"3 POS? 1\n", b"0 2 1=1.5\n"))
    stage = make_stage(fake, address=3)
    with pytest.raises(ReplyError, match="prefix"):
        stage.position()
    fake.expect((b"3 *IDN?\n", b"0 3 " + IDN), (b"3 ERR?\n", b"0 3 0\n"),
                (b"3 POS? 1\n", b"1=1.5\n"))
    with pytest.raises(ReplyError, match="prefix"):
        stage.position()


# ----------------------------------------------------------------------------- motion

def test_set_velocity_and_move_exact_bytes(stage, fake):
    fake.expect((b"VEL 1 2\nERR?\n", b"0\n"), STATUS_OK, (b"MOV 1 12.5\nERR?\n", b"0\n"),
                STATUS_OK, (b"MOV 1 0.000001\nERR?\n", b"0\n"),
                STATUS_OK, (b"MOV 1 50\nERR?\n", b"0\n"))
    stage.set_velocity(2e-3)
    stage.move_to(0.0125)
    stage.move_to(1e-9)
    stage.move_to(0.05)          # exactly the upper limit is allowed
    fake.assert_done()


def test_move_with_negative_axis_sign(fake):
    fake.expect(*connect_script(), STATUS_OK, (b"MOV 1 12.5\nERR?\n", b"0\n"))
    stage = make_stage(fake, axis_sign=-1)
    stage.move_to(-0.0125)
    with pytest.raises(LimitExceeded):
        stage.move_to(0.0125)
    fake.assert_done()


@pytest.mark.parametrize("v", [0.02, 0.0100001, 0.0, -1e-3, float("nan"), float("inf"), "abc",
                               1e-12])
def test_bad_velocity_is_refused_before_sending(stage, fake, v):
    with pytest.raises((LimitExceeded, ValueError)):
        stage.set_velocity(v)
    assert fake.written.endswith(CONNECT_END)  # nothing sent after connect


@pytest.mark.parametrize("x", [0.0501, -1e-6, float("nan"), float("-inf"), None])
def test_move_outside_limits_is_refused_before_sending(stage, fake, x):
    with pytest.raises(LimitExceeded):
        stage.move_to(x)
    assert fake.written.endswith(CONNECT_END)


@pytest.mark.parametrize("code, cls", [
    (5, NotReady), (7, LimitExceeded), (8, LimitExceeded), (1024, MotionError),
    (2, ReplyError), (307, ReplyError), (10, DeviceError), (999, DeviceError),
])
def test_controller_error_after_move_maps_to_exception(stage, fake, code, cls):
    fake.expect(STATUS_OK, (b"MOV 1 10\nERR?\n", f"{code}\n".encode()))
    with pytest.raises(cls) as info:
        stage.move_to(0.01)
    assert info.value.code == code and info.value.device == "z"
    assert info.value.vendor_text
    assert str(code) in str(info.value)


def test_velocity_error_8_from_controller(stage, fake):
    fake.expect((b"VEL 1 3\nERR?\n", b"8\n"))
    with pytest.raises(LimitExceeded) as info:
        stage.set_velocity(3e-3)
    assert info.value.code == 8 and info.value.vendor_text == "Velocity out of limits"


def test_check_errors_off_sends_no_err_query(fake):
    fake.expect(*connect_script(), (b"VEL 1 1\n", None), STATUS_OK, (b"MOV 1 20\n", None))
    stage = make_stage(fake, check_errors=False)
    stage.set_velocity(1e-3)
    stage.move_to(0.02)
    fake.assert_done()


def test_check_errors_off_refuses_move_when_unreferenced(fake):
    fake.expect(*connect_script(ref=b"0"))
    stage = make_stage(fake, check_errors=False)
    with pytest.raises(NotReady):
        stage.move_to(0.01)
    fake.assert_done()


def test_stop_sends_control_byte_then_err_and_accepts_10(stage, fake):
    fake.expect((b"\x18ERR?\n", b"10\n"))
    stage.stop()
    fake.assert_done()
    assert fake.written.endswith(b"\x18ERR?\n")


def test_stop_falls_back_to_stp(stage, fake):
    fake.expect((b"\x18ERR?\n", b"0\n"), (b"STP\nERR?\n", b"10\n"))
    stage.stop()
    fake.assert_done()


def test_stop_with_lost_confirmation_sends_stp_at_once_then_confirms(stage, fake):
    """The STP line goes out before any resynchronisation (LF first: ends a partial line);
    the confirmation then resyncs and accepts the 10 it finds."""
    fake.expect((b"\x18ERR?\n", None), (b"\nSTP\n", None),
                (b"*IDN?\n", IDN), (b"ERR?\n", b"10\n"), (b"ERR?\n", b"0\n"))
    stage.stop()
    fake.assert_done()


def test_stop_on_a_dead_line_still_writes_both_stops(stage, fake):
    fake.expect((b"\x18ERR?\n", None), (b"\nSTP\n", None), (b"*IDN?\n", None))
    with pytest.raises(DeviceTimeout):
        stage.stop()
    fake.assert_done()


def test_halt_on_a_degraded_line_is_written_before_resynchronising(stage, fake):
    fake.expect((b"POS? 1\n", None))
    with pytest.raises(DeviceTimeout):
        stage.position()
    fake.expect((b"\nHLT 1\n", None), (b"*IDN?\n", IDN), (b"ERR?\n", b"10\n"),
                (b"ERR?\n", b"0\n"))
    stage.halt()
    fake.assert_done()


def test_stop_reports_unexpected_error_after_stp(stage, fake):
    fake.expect((b"\x18ERR?\n", b"1024\n"), (b"STP\nERR?\n", b"1024\n"))
    with pytest.raises(MotionError):
        stage.stop()


@pytest.mark.parametrize("reply", [b"10\n", b"0\n"])
def test_halt(stage, fake, reply):
    fake.expect((b"HLT 1\nERR?\n", reply))
    stage.halt()
    fake.assert_done()


def test_halt_error(stage, fake):
    fake.expect((b"HLT 1\nERR?\n", b"5\n"))
    with pytest.raises(NotReady):
        stage.halt()


def test_wait_until_still_checks_errors(stage, fake):
    clock = VirtualClock()
    fake.expect((b"\x05", b"1\n"), (b"\x05", b"0\n"), (b"ERR?\n", b"0\n"))
    stage.wait_until_still(clock, timeout=1.0, poll=0.01)
    assert clock.now() == pytest.approx(0.01)
    fake.expect((b"\x05", b"0\n"), (b"ERR?\n", b"1024\n"))
    with pytest.raises(MotionError):
        stage.wait_until_still(clock)
    fake.assert_done()


# ----------------------------------------------------------------------------- referencing

def reference_script(method=b"FRF", servo=b"0", ron=b"1"):
    s = [(b"SVO? 1\n", b"1=" + servo + b"\n")]
    if servo == b"0":
        s.append((b"SVO 1 1\nERR?\n", b"0\n"))
    s.append((b"RON? 1\n", b"1=" + ron + b"\n"))
    if ron == b"0":
        s.append((b"RON 1 1\nERR?\n", b"0\n"))
    s.append((method + b" 1\nERR?\n", b"0\n"))
    return s


@pytest.mark.parametrize("method", ["FRF", "FNL", "FPL"])
def test_reference_sequence(fake, method):
    fake.expect(*connect_script(servo=b"0", ref=b"0"))
    clock = VirtualClock()
    stage = make_stage(fake, reference_method=method.lower(), clock=clock, poll_interval=0.1)
    fake.expect(*reference_script(method.encode(), ron=b"0"),
                (b"\x07", b"\xb0\n"), (b"\x07", b"\xb0\n"), (b"\x07", b"\xb1\n"),
                (b"ERR?\n", b"0\n"), (b"FRF? 1\n", b"1=1\n"))
    stage.reference(timeout=5.0)
    fake.assert_done()
    assert clock.now() == pytest.approx(0.2)


def test_reference_timeout_stops_the_axis(stage, fake):
    clock = VirtualClock()
    stage._clock = clock
    stage.poll_interval = 1 / 32  # exact binary fractions: the poll count is deterministic
    fake.expect(*reference_script(servo=b"1"))
    fake.expect(*[(b"\x07", b"\xb0\n")] * 5, (b"\x18ERR?\n", b"10\n"))
    with pytest.raises(DeviceTimeout, match="reference"):
        stage.reference(timeout=0.125)
    fake.assert_done()


def test_reference_ending_unreferenced(stage, fake):
    fake.expect(*reference_script(servo=b"1"), (b"\x07", b"\xb1\n"), (b"ERR?\n", b"0\n"),
                (b"FRF? 1\n", b"1=0\n"))
    with pytest.raises(NotReady):
        stage.reference()


def test_reference_refused_by_controller(stage, fake):
    fake.expect((b"SVO? 1\n", b"1=1\n"), (b"RON? 1\n", b"1=1\n"), (b"FRF 1\nERR?\n", b"5\n"))
    with pytest.raises(NotReady) as info:
        stage.reference()
    assert info.value.code == 5


# ----------------------------------------------------------------------------- faults

def test_timeout_then_resynchronisation(stage, fake):
    fake.expect((b"POS? 1\n", None))
    with pytest.raises(DeviceTimeout):
        stage.position()
    # the late reply arrives; the next exchange flushes, syncs on *IDN?, clears ERR?
    fake.feed(b"1=12.5\n")
    fake.expect((b"*IDN?\n", b"1=12.5\n" + IDN), (b"ERR?\n", b"0\n"),
                (b"POS? 1\n", b"1=13\n"))
    assert stage.position() == pytest.approx(0.013)
    assert stage.stats["resyncs"] == 1
    fake.assert_done()


def test_garbled_reply_then_resynchronisation(stage, fake):
    fake.expect((b"\x05", b"\x1bG\n"))
    with pytest.raises(ReplyError):
        stage.is_moving()
    fake.expect((b"*IDN?\n", IDN), (b"ERR?\n", b"0\n"), (b"\x05", b"0\n"))
    assert stage.is_moving() is False
    fake.assert_done()


def test_resync_reports_motion_error(stage, fake):
    fake.expect((b"POS? 1\n", b"garbage\n"))
    with pytest.raises(ReplyError):
        stage.position()
    fake.expect((b"*IDN?\n", IDN), (b"ERR?\n", b"1024\n"))
    with pytest.raises(MotionError):
        stage.position()
    fake.expect((b"POS? 1\n", b"1=1\n"))
    assert stage.position() == pytest.approx(0.001)


def test_unsolicited_bytes_are_discarded(stage, fake):
    fake.feed(b"1=99\n")
    fake.expect((b"POS? 1\n", b"1=1\n"))
    assert stage.position() == pytest.approx(0.001)
    assert stage.stats["discarded_bytes"] == 5


@pytest.mark.parametrize("where", ["write", "read"])
def test_vanished_port_is_connection_lost_and_reconnect_works(stage, fake, where):
    if where == "write":
        fake.expect((b"POS? 1\n", serial.SerialException("write failed: [Errno 5] EIO")))
    else:
        fake.expect((b"POS? 1\n", None))
        fake.read_error = serial.SerialException("read failed: [Errno 5] EIO")
    with pytest.raises(ConnectionLost):
        stage.position()
    assert not stage.connected and not fake.is_open
    with pytest.raises(NotReady):
        stage.position()
    fake.read_error = None
    fake.expect(*connect_script(), (b"POS? 1\n", b"1=2\n"))
    stage.connect()
    assert stage.position() == pytest.approx(0.002)
    fake.assert_done()


def test_write_timeout_is_a_device_timeout(stage, fake):
    fake.expect((b"POS? 1\n", serial.SerialTimeoutException("Write timeout")))
    with pytest.raises(DeviceTimeout):
        stage.position()


def test_command_lines_may_not_carry_line_ends(stage):
    with pytest.raises(ValueError):
        stage.query("POS? 1\r")
    with pytest.raises(ValueError):
        stage.command("MOV 1 1\nMOV 1 2")


def test_generic_command(stage, fake):
    fake.expect((b"ACC 1 20\nERR?\n", b"0\n"), (b"DEC 1 -1\nERR?\n", b"17\n"))
    stage.command("ACC 1 20")
    with pytest.raises(LimitExceeded):
        stage.command("DEC 1 -1")


def test_close_is_idempotent(stage, fake):
    stage.close()
    stage.close()
    assert not stage.connected and not fake.is_open


class RespondingSerial(ScriptedSerial):
    """A fake port that answers every complete line with ``responder(line)``, after a short
    pause, so that concurrent callers really overlap."""

    def __init__(self, responder):
        super().__init__()
        self.responder = responder

    def write(self, data: bytes) -> int:
        assert b"\r" not in data
        self._pending += data
        while b"\n" in self._pending:
            line, _, rest = bytes(self._pending).partition(b"\n")
            self._pending[:] = rest
            time.sleep(0.0002)
            self._rx += self.responder(line)
        return len(data)

    def read(self, size: int = 1) -> bytes:
        time.sleep(0.00005)  # let the other thread run between bytes, as a real port would
        if not self._rx:
            return b""
        out = bytes(self._rx[:1])  # one byte at a time: maximal chance of interleaving
        del self._rx[:1]
        return out

    @property
    def in_waiting(self) -> int:
        return 0


def test_concurrent_callers_each_get_their_own_reply():
    """A poller and a second thread share the driver: the lock spans each exchange."""
    def responder(line):
        if line == b"*IDN?":
            return IDN
        answers = {b"ERR?": b"0\n", b"CSV?": b"2.0\n", b"TMN? 1": b"1=0\n",
                   b"TMX? 1": b"1=50\n", b"SPA? 1 0xA": b"1 0xA=10\n", b"SVO? 1": b"1=1\n",
                   b"FRF? 1": b"1=1\n", b"POS? 1": b"1=12.25\n", b"ONT? 1": b"1=0\n",
                   b"ACC? 1": b"1=50\n", b"DEC? 1": b"1=50\n",
                   b"RON? 1": b"1=1\n", b"LIM? 1": b"1=1\n", b"TRS? 1": b"1=1\n",
                   b"HLP?": HELP, b"VER?": b"FW_ARM: V1\n"}
        return answers[line]

    fake = RespondingSerial(responder)
    stage = C863Stage("z", port="/dev/fake", serial_factory=fake, timeout=1.0)
    stage.connect()
    errors, values = [], {"pos": [], "ont": []}

    def worker(key, fn, n=150):
        try:
            for _ in range(n):
                values[key].append(fn())
        except Exception as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=("pos", stage.position)),
               threading.Thread(target=worker, args=("ont", stage.on_target))]
    for th in threads:
        th.start()
    for th in threads:
        th.join(10)
    assert not errors, errors[:3]
    assert values["pos"] == [0.01225] * 150 and values["ont"] == [False] * 150


# ----------------------------------------------------------------------------- helpers

def test_find_reply_end_and_decode():
    assert find_reply_end(b"a \nb \nc\nrest") == 8
    assert find_reply_end(b"a \nb \n") == -1
    assert find_reply_end(b"\n") == 1
    assert decode_reply(b"0 1 x \ny\n", "0 1 ") == ["x", "y"]
    with pytest.raises(ReplyError):
        decode_reply(b"x \n")
    assert parse_keyed("1 0XA=5", "1 0xA") == "5"
    assert parse_keyed("1 10=5", "1 0xA") == "5"
    with pytest.raises(ReplyError):
        parse_keyed("1 0x49=5", "1 0xA")
    assert parse_float("+0001.2500") == 1.25
    with pytest.raises(ReplyError):
        parse_float("١٢")  # non-ASCII digits are not GCS numbers


@pytest.mark.parametrize("x, s", [(12.5, "12.5"), (2.0, "2"), (1e-6, "0.000001"),
                                  (1e-9, "0"), (-0.0, "0"), (-3.25, "-3.25"),
                                  (12.500000000000002, "12.5")])
def test_format_number(x, s):
    assert format_number(x) == s


@pytest.mark.parametrize("code, cls", [(5, NotReady), (7, LimitExceeded), (8, LimitExceeded),
                                       (17, LimitExceeded), (1024, MotionError),
                                       (1, ReplyError), (15, ReplyError),
                                       (10, DeviceError)])
def test_error_mapping(code, cls):
    exc = error_for_code(code, device="z", context="MOV 1 1")
    assert type(exc) is cls and exc.code == code and exc.device == "z"


def test_build_from_rig_configuration():
    from rigs import RigConfigError, build_rig

    clock = VirtualClock()
    rig = build_rig({"devices": {"stage": {"backend": "pi_c863", "port": "/dev/ttyUSB7",
                                           "axis_sign": -1, "reference_method": "FNL",
                                           "timeout": 0.5}}}, clock=clock)
    stage = rig.stage
    assert isinstance(stage, C863Stage) and stage._clock is clock
    assert (stage.port, stage.axis_sign, stage.reference_method, stage.timeout) == (
        "/dev/ttyUSB7", -1, "FNL", 0.5)
    assert not stage.connected  # building never opens the port
    with pytest.raises(RigConfigError, match="baud"):
        build_rig({"devices": {"stage": {"backend": "pi_c863", "port": "x", "baud": 9600}}})
    with pytest.raises(RigConfigError, match="axis_sign"):
        build_rig({"devices": {"stage": {"backend": "pi_c863", "port": "x", "axis_sign": 2}}})
    with pytest.raises(RigConfigError, match="port"):
        build_rig({"devices": {"stage": {"backend": "pi_c863"}}})


def test_build_signature():
    class Ctx:
        clock = VirtualClock()
        source = "<test>"

    stage = build("stage", {"port": "/dev/x"}, Ctx())
    assert stage.name == "stage" and stage.baudrate == 115200 and stage.address is None


# ----------------------------------------------------------------------------- error table

@pytest.mark.parametrize("code, text", [
    (1, "Parameter syntax error"), (2, "Unknown command"),
    (5, "Unallowable move attempted on unreferenced axis, or move attempted with servo off"),
    (10, "Controller was stopped by command"), (16, "Unknown stage name"),
    (216, "The connected stage has driven into a limit switch, some controllers need CLR to "
          "resume operation"),
    (1024, "Motion error: position error too large, servo is switched off automatically"),
])
def test_documented_error_texts(code, text):
    """Codes and meanings as MS249E section 8.7 prints them."""
    from drivers.gcs_errors import CONTROLLER_ERRORS, error_symbol, error_text

    assert error_text(code) == text
    assert len(CONTROLLER_ERRORS) > 200 and all(c >= 0 for c in CONTROLLER_ERRORS)
    assert error_symbol(1024) == "MOTION_ERROR" and error_symbol(216) == "ON_LIMIT_SWITCH"
    assert "host library" in error_text(-1024) and "not in" in error_text(99999)


def test_limit_switch_error_is_reported_with_its_code(stage, fake):
    from drivers.pi_c863 import LimitSwitchError

    fake.expect((b"\x05", b"0\n"), (b"ERR?\n", b"216\n"))
    with pytest.raises(LimitSwitchError) as info:
        stage.wait_until_still(VirtualClock())
    assert info.value.code == 216 and "limit switch" in info.value.vendor_text
    assert stage.first_fault is not None and stage.first_fault.code == 216


def test_first_error_of_a_motion_is_not_masked_by_the_next_move(stage, fake):
    """After 1024 a move is not even sent (the controller would answer it with 5, servo off):
    the driver reports the motion error."""
    fake.expect((b"\x05", b"0\n"), (b"ERR?\n", b"1024\n"))
    with pytest.raises(MotionError):
        stage.wait_until_still(VirtualClock())
    with pytest.raises(MotionError) as info:
        stage.move_to(0.015)
    assert info.value.code == 1024 and "MOV not sent" in str(info.value)
    assert [c for c, _, _ in stage.errors_seen] == [1024]
    fake.assert_done()


def test_a_fault_latched_during_a_hold_is_read_before_the_next_move(stage, fake):
    """The controller latched 1024 while nobody asked (a hold): the status register's error
    flag makes the driver read ERR? before MOV, and the move is refused with the fault, not
    with the 5 the MOV would get (MS249E: ERR? keeps only the last error)."""
    fake.expect((b"\x04", b"0x0100\n"), (b"ERR?\n", b"1024\n"))
    with pytest.raises(MotionError) as info:
        stage.move_to(0.015)
    assert info.value.code == 1024
    health = stage.health
    fake.expect((b"\x04", b"0x0000\n"))
    h = health()
    assert h.fault is not None and h.fault.code == 1024 and not h.servo_on
    fake.assert_done()


def test_the_error_code_of_a_refused_command_after_a_fault_names_both(stage, fake):
    """A command refused with 5 after a latched fault reports the first fault with the later
    code (the consequence)."""
    fake.expect((b"\x05", b"0\n"), (b"ERR?\n", b"1024\n"), (b"VEL 1 1\nERR?\n", b"5\n"))
    with pytest.raises(MotionError):
        stage.wait_until_still(VirtualClock())
    with pytest.raises(MotionError) as info:
        stage.set_velocity(1e-3)
    assert info.value.code == 1024 and info.value.later_code == 5
    assert "error 5" in str(info.value) and "1024" in str(info.value)
    fake.assert_done()


def test_recover_after_motion_error_switches_the_servo_on(stage, fake):
    fake.expect((b"\x05", b"0\n"), (b"ERR?\n", b"1024\n"))
    with pytest.raises(MotionError):
        stage.wait_until_still(VirtualClock())
    fake.expect((b"ERR?\n", b"0\n"), (b"SVO? 1\n", b"1=0\n"), (b"SVO 1 1\nERR?\n", b"0\n"),
                (b"SVO? 1\n", b"1=1\n"), (b"FRF? 1\n", b"1=1\n"),
                (b"RON? 1\nERR?\n", b"1=1\n0\n"), STATUS_OK, (b"MOV 1 15\nERR?\n", b"0\n"))
    stage.recover()
    assert stage.last_recovery == {"first_error": 1024, "error_read": 0,
                       "actions": ["ERR? -> 0 (No error)", "SVO 1 1 (the servo was off)"],
                       "servo": True, "referenced": True, "can_move": True}
    assert stage.first_fault is None
    stage.move_to(0.015)
    fake.assert_done()


def test_recover_after_limit_switch_sends_clr_where_the_controller_offers_it(fake):
    help_with_clr = b"The following commands are valid: \nCLR Clear Status \nend of help\n"
    fake.expect(*connect_script(help=help_with_clr))
    stage = make_stage(fake)
    assert "CLR" in stage.supported_commands
    fake.expect((b"ERR?\n", b"216\n"), (b"SVO? 1\n", b"1=1\n"), (b"CLR 1\nERR?\n", b"0\n"),
                (b"FRF? 1\n", b"1=1\n"), (b"RON? 1\nERR?\n", b"1=1\n0\n"))
    stage.recover()
    outcome = stage.last_recovery
    assert outcome["first_error"] == 216 and outcome["can_move"]
    assert outcome["actions"][-1].startswith("CLR 1")
    fake.assert_done()


def test_recover_without_clr_and_unreferenced_axis_says_it_cannot_move(stage, fake):
    fake.expect((b"ERR?\n", b"216\n"), (b"SVO? 1\n", b"1=1\n"), (b"FRF? 1\n", b"1=0\n"),
                (b"RON? 1\nERR?\n", b"1=1\n0\n"))
    with pytest.raises(NotReady, match="not referenced") as info:
        stage.recover()         # HLP? listed no CLR: none is sent
    assert info.value.code == 216
    outcome = stage.last_recovery
    assert outcome["can_move"] is False and outcome["referenced"] is False
    assert stage.first_fault is not None and stage.first_fault.code == 216
    fake.assert_done()


# ----------------------------------------------------------------------------- tolerant connect

@pytest.mark.parametrize("refused", ["CSV", "RON", "LIM", "TRS", "HLP", "VER", "SVO", "FRF"])
def test_unsupported_optional_query_is_recorded_not_fatal(fake, refused):
    fake.expect(*connect_script(**{refused: b"2"}), (b"POS? 1\n", b"1=1\n"))
    stage = make_stage(fake)
    unsupported = stage.info.extra["unsupported"]
    assert list(unsupported) == [next(c for c in ("CSV?", "RON?", "LIM?", "TRS?", "HLP?",
                                                  "VER?", "SVO?", "FRF?")
                                      if c.startswith(refused))]
    assert "error 2 (Unknown command)" in next(iter(unsupported.values()))
    assert stage.position() == pytest.approx(0.001)   # the line stayed in sync
    assert stage.stats["resyncs"] == 0
    fake.assert_done()


def test_unanswered_max_velocity_falls_back_to_the_current_velocity(fake):
    script = connect_script(SPA=b"54")
    script.insert(6, probe(b"", b"", b"VEL? 1", b"1=2.5\n"))
    fake.expect(*script)
    stage = make_stage(fake)
    assert stage.max_velocity == pytest.approx(0.0025)
    assert stage.info.extra["max_velocity_source"].startswith("VEL?")
    assert "error 54 (Unknown parameter)" in stage.info.extra["unsupported"]["SPA?"]
    fake.assert_done()


def test_silent_optional_query_times_out_resyncs_and_connect_goes_on(fake):
    script = connect_script()
    i = next(k for k, (sent, _) in enumerate(script) if sent.startswith(b"LIM?"))
    script[i] = (script[i][0], None)           # no reply at all, not even to ERR?
    script.insert(i + 1, (b"*IDN?\n", IDN))
    script.insert(i + 2, (b"ERR?\n", b"0\n"))
    fake.expect(*script)
    stage = make_stage(fake, timeout=0.05)
    assert "no reply" in stage.info.extra["unsupported"]["LIM?"]
    assert stage.stats["resyncs"] == 1
    fake.assert_done()


def test_unanswered_travel_window_is_a_clear_connect_error(fake):
    fake.expect(*connect_script()[:3], probe(b"", b"", b"TMN? 1", None, b"2"))
    stage = make_stage(fake, connect=False)
    with pytest.raises(ReplyError, match="TMN.*travel window"):
        stage.connect()
    assert not stage.connected


# ----------------------------------------------------------------------------- same device

def test_reconnect_to_another_controller_is_refused(fake):
    from drivers.errors import WrongDevice

    stage = make_stage(fake)
    other = IDN.replace(b"0123456789", b"0000000042")
    fake.expect((b"*IDN?\n", other))
    with pytest.raises(WrongDevice) as info:
        stage.connect()
    assert "0000000042" in info.value.found and "0123456789" in info.value.expected
    assert not stage.connected and not fake.is_open
    fake.assert_done()        # nothing but *IDN? was sent to the other controller


def test_resync_that_finds_another_controller_refuses_it(stage, fake):
    from drivers.errors import WrongDevice

    fake.expect((b"POS? 1\n", None))
    with pytest.raises(DeviceTimeout):
        stage.position()
    fake.expect((b"*IDN?\n", IDN.replace(b"C-863.11", b"C-863.12")))
    with pytest.raises(WrongDevice):
        stage.position()
    assert not stage.connected
    fake.assert_done()


def test_reconnect_to_the_same_controller_is_accepted(fake):
    stage = make_stage(fake)
    stage.close()
    fake.expect(*connect_script())
    assert stage.connect().serial == "0123456789"
    fake.assert_done()


def test_recover_on_a_line_that_needs_resynchronising(stage, fake):
    """The resync finds the motion error (and so clears it); recover goes on from there."""
    fake.expect((b"POS? 1\n", b"garbage\n"))
    with pytest.raises(ReplyError):
        stage.position()
    fake.expect((b"*IDN?\n", IDN), (b"ERR?\n", b"1024\n"), (b"SVO? 1\n", b"1=0\n"),
                (b"SVO 1 1\nERR?\n", b"0\n"), (b"SVO? 1\n", b"1=1\n"),
                (b"FRF? 1\n", b"1=1\n"), (b"RON? 1\nERR?\n", b"1=1\n0\n"))
    stage.recover()
    outcome = stage.last_recovery
    assert outcome["first_error"] == 1024 and outcome["error_read"] == 1024
    assert outcome["can_move"] and stage.first_fault is None
    fake.assert_done()


def test_malformed_optional_reply_is_recorded_and_the_line_resynchronised(fake):
    script = connect_script()
    i = next(k for k, (sent, _) in enumerate(script) if sent.startswith(b"TRS?"))
    script[i] = (script[i][0], b"1=maybe\n0\n")
    script.insert(i + 1, (b"*IDN?\n", IDN))
    script.insert(i + 2, (b"ERR?\n", b"0\n"))
    fake.expect(*script)
    stage = make_stage(fake)
    assert "unexpected reply" in stage.info.extra["unsupported"]["TRS?"]
    assert "reference_switch" not in stage.info.extra
    fake.assert_done()
