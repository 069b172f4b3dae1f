"""The C-863 emulator (an independent witness: its own parser, number grammar and error
table, no import from ``drivers``): every documented command byte for byte on the model,
GCS behaviour and error codes over a real pseudo-terminal with a plain pyserial client,
trapezoidal motion in virtual time, limit switches, honest unplug, fault switches seen
through the real driver (also over ``socket://``), fuzzing of both parsers, and the Stage
contract suite for driver + emulator. No wall-clock assertions: line timeouts are driven by
the wall time handed to the model, and pty exchanges are checked by the order of replies.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
import termios
import threading
import time
from pathlib import Path

import pytest
import serial
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.clock import MonotonicClock, VirtualClock
from drivers.errors import (
    ConnectionLost,
    DeviceTimeout,
    LimitExceeded,
    NotReady,
    ReplyError,
    WrongDevice,
)
from drivers.gcs_errors import CONTROLLER_ERRORS
from drivers.pi_c863 import C863Stage, LimitSwitchError, MotionError, decode_reply, find_reply_end
from sim_hardware.c863_emulator import C863Emulator, garble
from sim_hardware.c863_model import COMMAND_HELP, ERROR_NAMES, PARAMETERS, C863Model
from sim_hardware.trapezoid import plan_brake, plan_move
from tests.contracts import StageContract
from tests.test_pi_c863_protocol import ScriptedSerial, connect_script

ROOT = Path(__file__).resolve().parents[1]


class Client:
    """A plain pyserial GCS client (no driver) for emulator-level checks."""

    def __init__(self, port: str):
        # exclusive: other processes' clients (the driver locks too) cannot open this pty
        # should they hold its path from an earlier emulator that had the same number
        self.ser = serial.Serial(port, 115200, timeout=0.02, exclusive=True)
        self.buf = bytearray()

    def send(self, data: bytes) -> None:
        self.ser.write(data)

    def reply(self, timeout: float = 5.0) -> bytes:
        deadline = time.monotonic() + timeout
        while True:
            end = find_reply_end(self.buf)
            if end >= 0:
                out = bytes(self.buf[:end])
                del self.buf[:end]
                return out
            if time.monotonic() > deadline:
                raise AssertionError(f"no reply within {timeout} s (got {bytes(self.buf)!r})")
            self.buf += self.ser.read(max(1, self.ser.in_waiting))

    def ask(self, data: bytes) -> bytes:
        self.send(data)
        return self.reply()

    def value(self, data: bytes) -> str:
        return self.ask(data).decode("cp1252").rstrip("\n").split("=", 1)[-1]

    def err(self) -> int:
        return int(self.ask(b"ERR?\n"))

    def sync(self) -> None:
        """Wait until everything sent so far has been executed (a query without side
        effects). Needed before advancing a virtual clock: a command is executed at the
        virtual time at which the emulator reads it."""
        assert self.ask(b"CSV?\n") == b"2.0\n"

    def silent(self) -> bool:
        """True if nothing was answered to what was sent so far: the reply to a query sent
        now (``CSV?``) must be the first reply that arrives (event order, no waiting)."""
        return self.ask(b"CSV?\n") == b"2.0\n"

    def close(self) -> None:
        self.ser.close()


@pytest.fixture
def make_emu():
    made = []

    def _make(clock=None, **kw):
        emu = C863Emulator(clock, **kw)
        emu.start()
        made.append(emu)
        return emu

    yield _make
    for emu in made:
        emu.stop()


@pytest.fixture
def client_of():
    made = []

    def _open(emu):
        c = Client(emu.port)
        made.append(c)
        return c

    yield _open
    for c in made:
        c.close()


@pytest.fixture
def vclock():
    return VirtualClock()


@pytest.fixture
def ready(make_emu, client_of, vclock):
    """Emulator (virtual clock) referenced with servo on at 10 mm, and a raw client."""
    emu = make_emu(vclock, servo=True, referenced=True, initial_position=10.0)
    return emu, client_of(emu)


# ----------------------------------------------------------------------------- pty basics

def test_pty_is_raw_and_replies_carry_no_cr(make_emu, client_of):
    emu = make_emu()
    fd = os.open(emu.pty_path, os.O_RDWR | os.O_NOCTTY)
    try:
        _, _, _, lflag, *_ = termios.tcgetattr(fd)
        iflag, oflag = termios.tcgetattr(fd)[:2]
    finally:
        os.close(fd)
    assert not lflag & (termios.ECHO | termios.ICANON)
    assert not oflag & termios.OPOST and not iflag & termios.ICRNL
    c = client_of(emu)
    reply = c.ask(b"*IDN?\n")
    assert reply.startswith(b"(c)") and b"C-863" in reply and b"\r" not in reply
    assert reply.split(b",")[1].strip().startswith(b"C-863")


def test_client_can_close_and_reopen(make_emu, client_of):
    emu = make_emu(servo=True, referenced=True)
    c = Client(emu.port)
    c.send(b"POS? 1\n")  # leave an unread reply behind
    c.close()
    c = client_of(emu)
    c.send(b"CSV?\n")
    replies = [c.reply()]
    while replies[-1] != b"2.0\n":   # the left-over POS? reply may or may not come first
        replies.append(c.reply())
    assert replies[:-1] in ([], [b"1=10.0000\n"])
    assert emu.stats["eio"] == 0 and emu.running


def test_basic_queries(ready):
    emu, c = ready
    assert c.ask(b"CSV?\n") == b"2.0\n"
    assert c.ask(b"SAI? ALL\n") == b"1\n"
    assert c.ask(b"SAI?\n") == b"1\n"
    assert c.ask(b"CST? 1\n") == b"1=M-451.1DG\n"
    assert c.ask(b"TMN? 1\n") == b"1=0.0000\n"
    assert c.ask(b"TMX? 1\n") == b"1=50.0000\n"
    assert c.ask(b"SPA? 1 0xA\n") == b"1 0xA=10.000000\n"
    assert c.ask(b"SPA? 1 0x49\n") == b"1 0x49=5.000000\n"
    assert c.ask(b"VEL? 1\n") == b"1=5.000000\n"
    assert c.ask(b"POS?\n") == b"1=10.0000\n"      # no argument: all axes
    assert c.ask(b"SVO? 1\n") == b"1=1\n"
    assert c.ask(b"RON? 1\n") == b"1=1\n"
    assert c.ask(b"FRF? 1\n") == b"1=1\n"
    assert c.ask(b"ONT? 1\n") == b"1=1\n"
    assert c.ask(b"TIO?\n") == b"I=4 \nO=4\n"
    c.send(b"CST 1 M-451.DG\nACC 1 40\nDEC 1 30\nSPA 1 0x49 3\nDIO 1 1\n")
    assert c.ask(b"CST? 1\n") == b"1=M-451.DG\n"
    assert c.ask(b"ACC? 1\n") == b"1=40.000000\n"
    assert c.ask(b"DEC? 1\n") == b"1=30.000000\n"
    assert c.ask(b"VEL? 1\n") == b"1=3.000000\n"
    assert c.err() == 0


def test_help_is_a_well_formed_multi_line_reply(ready):
    _, c = ready
    reply = c.ask(b"HLP?\n")
    lines = reply.split(b" \n")
    assert len(lines) > 30 and lines[-1].endswith(b"\n") and not lines[-1].endswith(b" \n")
    text = b"".join(lines)
    for cmd in (b"MOV?", b"POS?", b"FRF", b"HLT", b"STP", b"#24", b"SPA?", b"ONT?"):
        assert b"\n" + cmd + b" " in b"\n" + reply.replace(b" \n", b"\n")
    assert text


def test_nul_prefix_on_multi_line_replies(make_emu, client_of):
    c = client_of(make_emu(nul_prefix=True))
    assert c.ask(b"TIO?\n") == b"\x00I=4 \nO=4\n"
    assert c.ask(b"CSV?\n") == b"2.0\n"


# ----------------------------------------------------------------------------- error codes

ERROR_CASES = [
    ("fresh", b"FOO 1\n", 2), ("fresh", b"*IDN?\r\n", 2),
    ("fresh", b"POS? 1\r\n", 15), ("fresh", b"MOV 1 10\n", 5),
    ("fresh", b"SVO 1 1\nMOV 1 10\n", 5), ("fresh", b"FRF 1\n", 5),
    ("ready", b"MOV 1 50.001\n", 7), ("ready", b"MOV 1 -0.1\n", 7), ("ready", b"MVR 1 45\n", 7),
    ("ready", b"VEL 1 10.5\n", 8), ("ready", b"VEL 1 0\n", 8), ("ready", b"SPA 1 0x49 11\n", 8),
    ("ready", b"STP\n", 10), ("ready", b"HLT 1\n", 10), ("ready", b"HLT\n", 10),
    ("ready", b"\x18", 10),
    ("ready", b"POS? 2\n", 15), ("ready", b"MOV A 1\n", 15),
    ("ready", b"SVO 1 2\n", 17), ("ready", b"ACC 1 -5\n", 17),
    ("ready", b"MOV 1 1 2\n", 24), ("ready", b"STP 1\n", 24), ("ready", b"POS? 1 1\n", 24),
    ("ready", b"MOV 1 1e\n", 25), ("ready", b"MOV 1 nan\n", 25), ("ready", b"MOV 1 1,5\n", 25),
    ("ready", b"MOV 1\n", 26), ("ready", b"MOV\n", 26),
    ("ready", b"SVO 1 x\n", 1),
    ("ready", b"SPA? 1 0x99\n", 54), ("ready", b"SPA? 1 zz\n", 54),
    ("ready", b"POS 1 3\n", 5),
    ("ready", b"X" * 300 + b"\n", 3),
    ("ready", b"MOV 1 20\n", 0), ("ready", b"\n\n", 0),
]


@pytest.mark.parametrize("state, line, code", ERROR_CASES)
def test_error_codes(make_emu, client_of, vclock, state, line, code):
    emu = make_emu(vclock, servo=(state == "ready"), referenced=(state == "ready"),
                   initial_position=10.0)
    c = client_of(emu)
    # none of these lines answers: the first reply must be the ERR? reply
    c.send(line)
    assert c.ask(b"ERR?\n") == f"{code}\n".encode()
    assert c.err() == 0  # reading cleared it


def test_partial_line_latches_307_and_is_not_executed():
    """The line timeout runs on the wall time handed to the model (here chosen)."""
    model = C863Model(VirtualClock(), line_timeout=0.1, servo=True, referenced=True)
    assert model.feed(b"MOV 1 30", wall=100.0) == []
    model.poll(wall=100.05)
    assert model.partial_deadline() == pytest.approx(100.1)
    model.poll(wall=100.2)
    assert model.feed(b"ERR?\n", wall=100.3) == [b"307\n"]
    assert model.feed(b"MOV? 1\n", wall=100.3) == [b"1=10.0000\n"]  # partial MOV dropped


def test_last_error_overwrites_and_failing_query_gives_no_reply(ready):
    _, c = ready
    c.send(b"FOO\nPOS? 7\n")
    assert c.silent()
    assert c.err() == 15


# ----------------------------------------------------------------------------- framing

def test_control_bytes_are_picked_out_anywhere(ready):
    _, c = ready
    c.send(b"POS\x05? 1\n")
    assert c.reply() == b"0\n"                # #5 answered at once
    assert c.reply() == b"1=10.0000\n"        # then the line it interrupted
    c.send(b"ERR\x07?\n")
    assert c.reply() == b"\xb1\n"
    assert c.reply() == b"0\n"
    assert c.ask(b"\x18ERR?\n") == b"10\n"
    status = c.ask(b"\x04")
    assert status.startswith(b"0x") and int(status, 16) & (1 << 12)  # servo on


def test_daisy_chain_addressing(make_emu, client_of):
    emu = make_emu(address=3, servo=True, referenced=True)
    c = client_of(emu)
    assert c.ask(b"3 POS? 1\n") == b"0 3 1=10.0000\n"
    assert c.ask(b"3 0 ERR?\n") == b"0 3 0\n"
    assert c.ask(b"3 5 CSV?\n") == b"5 3 2.0\n"
    assert c.ask(b"3 TIO?\n") == b"0 3 I=4 \nO=4\n"   # prefix on the first line only
    c.send(b"2 POS? 1\n2 FOO\n")                       # for another device: ignored
    assert c.ask(b"POS? 1\n") == b"1=10.0000\n"       # unaddressed: no prefix
    assert c.err() == 0
    c.send(b"3 MOV 1 99\n")
    assert c.ask(b"3 ERR?\n") == b"0 3 7\n"


# ----------------------------------------------------------------------------- motion

def test_trapezoidal_profile_in_virtual_time(ready, vclock):
    emu, c = ready
    c.send(b"VEL 1 2\nACC 1 20\nDEC 1 20\n")
    assert c.err() == 0
    t0 = vclock.now()
    c.send(b"MOV 1 15\n")
    assert c.ask(b"MOV? 1\n") == b"1=15.0000\n"
    # accelerate 0.1 s (0.1 mm), cruise 2.4 s at 2 mm/s, decelerate 0.1 s
    for dt, x in [(0.05, 10.025), (0.1, 10.1), (1.0, 11.9), (2.5, 14.9), (2.55, 14.975)]:
        vclock.sleep_until(t0 + dt)
        assert float(c.value(b"POS? 1\n")) == pytest.approx(x, abs=1e-4)
        assert emu.true_position() == pytest.approx(x / 1000, abs=1e-12)
        assert c.ask(b"\x05") == b"1\n"
        assert c.ask(b"ONT? 1\n") == b"1=0\n"
        assert int(c.ask(b"\x04"), 16) & (1 << 13)
    vclock.sleep_until(t0 + 2.6 + 1e-9)
    assert c.ask(b"\x05") == b"0\n"
    assert c.ask(b"POS? 1\n") == b"1=15.0000\n"
    assert c.ask(b"ONT? 1\n") == b"1=1\n"
    # the past is still known exactly (for coupling sampled sensors)
    assert emu.true_position(t0 + 1.0) == pytest.approx(0.0119, abs=1e-12)


def test_halt_decelerates_stop_is_immediate(ready, vclock):
    emu, c = ready
    c.send(b"VEL 1 2\nMOV 1 30\n")
    c.sync()
    vclock.sleep(1.0)
    x = float(c.value(b"POS? 1\n"))
    c.send(b"HLT 1\n")
    assert c.ask(b"\x05") == b"1\n"                  # still braking
    vclock.sleep(0.2)
    assert c.ask(b"\x05") == b"0\n"
    assert float(c.value(b"POS? 1\n")) == pytest.approx(x + 2 ** 2 / (2 * 20), abs=1e-4)
    assert c.ask(b"ONT? 1\n") == b"1=1\n"            # target = where it halted
    assert c.err() == 10
    c.send(b"MOV 1 40\n")
    c.sync()
    vclock.sleep(0.5)
    c.send(b"STP\n")
    assert c.ask(b"\x05") == b"0\n"                  # abrupt
    x = float(c.value(b"POS? 1\n"))
    vclock.sleep(1.0)
    assert float(c.value(b"POS? 1\n")) == x
    assert c.err() == 10


def test_velocity_change_during_move_and_mvr(ready, vclock):
    _, c = ready
    c.send(b"VEL 1 2\nMOV 1 20\n")
    c.sync()
    vclock.sleep(1.0)
    c.send(b"VEL 1 1\n")
    c.sync()
    vclock.sleep(0.5)                               # braking to 1 mm/s takes 0.05 s
    x1 = float(c.value(b"POS? 1\n"))
    vclock.sleep(1.0)
    x2 = float(c.value(b"POS? 1\n"))
    assert x2 - x1 == pytest.approx(1.0, abs=2e-4)
    c.send(b"MVR 1 -5\n")                           # relative to the commanded target 20
    assert c.ask(b"MOV? 1\n") == b"1=15.0000\n"
    vclock.sleep(30)
    assert c.ask(b"POS? 1\n") == b"1=15.0000\n"
    assert c.err() == 0


@pytest.mark.parametrize("cmd, end", [(b"FRF", 25.0), (b"FNL", 0.0), (b"FPL", 50.0)])
def test_referencing_is_busy_then_referenced(make_emu, client_of, vclock, cmd, end):
    emu = make_emu(vclock, initial_position=10.0)
    c = client_of(emu)
    assert c.ask(b"POS? 1\n") == b"1=0.0000\n"      # counts from 0 at power-on
    assert c.ask(b"FRF? 1\n") == b"1=0\n"
    c.send(b"SVO 1 1\n" + cmd + b" 1\n")
    assert c.err() == 0
    assert c.ask(b"\x07") == b"\xb0\n"
    assert int(c.ask(b"\x04"), 16) & (1 << 14)
    assert c.ask(b"\x05") == b"1\n"
    c.send(b"MOV 1 20\n")
    assert c.err() == 5                              # no moves while referencing
    vclock.sleep(12.0)
    assert c.ask(b"\x07") == b"\xb1\n"
    assert c.ask(b"FRF? 1\n") == b"1=1\n"
    assert float(c.value(b"POS? 1\n")) == pytest.approx(end)
    assert emu.true_position() == pytest.approx(end / 1000)


def test_stop_aborts_referencing(make_emu, client_of, vclock):
    c = client_of(make_emu(vclock))
    c.send(b"SVO 1 1\nFRF 1\n")
    c.sync()
    vclock.sleep(0.5)
    c.send(b"\x18")
    assert c.ask(b"\x07") == b"\xb1\n"
    assert c.ask(b"FRF? 1\n") == b"1=0\n"
    assert c.err() == 10


def test_limit_switch_stops_the_move_with_error_216(make_emu, client_of, vclock):
    """With reference mode off and a shifted position the soft limits no longer protect: the
    move ends at the positive limit switch (physical 50 mm), servo still on."""
    c = client_of(make_emu(vclock, servo=True, initial_position=10.0))
    c.send(b"RON 1 0\nPOS 1 0\nMOV 1 45\n")          # physical 55 mm: beyond the 50 mm end
    assert c.err() == 0
    vclock.sleep(20)
    assert c.ask(b"\x05") == b"0\n"
    assert int(c.ask(b"\x04"), 16) & 0b101 == 0b100  # positive limit switch active
    assert c.err() == 216
    assert c.ask(b"SVO? 1\n") == b"1=1\n"
    assert c.ask(b"POS? 1\n") == b"1=40.0000\n"
    c.send(b"MOV 1 30\n")                            # away from the switch: allowed
    assert c.err() == 0


def test_reboot_resets_state_and_ignores_input():
    model = C863Model(VirtualClock(), reboot_time=0.5, initial_position=10.0)
    model.feed(b"SVO 1 1\nFNL 1\n", wall=0.0)
    assert model.feed(b"RBT\nCSV?\n", wall=1.0) == []       # deaf right after RBT
    assert model.feed(b"CSV?\n", wall=1.4) == []
    assert model.feed(b"FRF? 1\nSVO? 1\n", wall=1.6) == [b"1=0\n", b"1=0\n"]


# ----------------------------------------------------------------------------- planner

@settings(max_examples=300, deadline=None)
@given(x0=st.floats(-50, 50), v0=st.floats(-20, 20), target=st.floats(-50, 50),
       vmax=st.floats(0.01, 20), acc=st.floats(0.1, 200), dec=st.floats(0.1, 200))
def test_planner_properties(x0, v0, target, vmax, acc, dec):
    traj = plan_move(1.0, x0, v0, target, vmax, acc, dec)
    assert traj.state(traj.t_end + 1e-9) == (target, 0.0)
    assert traj.state(1.0) == pytest.approx((x0, v0))
    prev = None
    for seg in traj.segments:
        assert seg.t1 > seg.t0
        if prev is not None:  # continuous position and velocity
            dt = prev.t1 - prev.t0
            assert seg.x0 == pytest.approx(prev.x0 + prev.v0 * dt + 0.5 * prev.a * dt * dt,
                                           abs=1e-9)
            assert seg.v0 == pytest.approx(prev.v0 + prev.a * dt, abs=1e-9)
        assert abs(seg.a) in (pytest.approx(acc), pytest.approx(dec), 0.0)
        prev = seg
    vlim = max(vmax, abs(v0)) + 1e-9
    n = 50
    for k in range(n + 1):
        t = 1.0 + (traj.t_end - 1.0) * k / n
        x, v = traj.state(t)
        assert abs(v) <= vlim and math.isfinite(x)
    if traj.segments:
        last = traj.segments[-1]
        dt = last.t1 - last.t0
        assert last.x0 + last.v0 * dt + 0.5 * last.a * dt * dt == pytest.approx(target, abs=1e-9)
    brake = plan_brake(0.0, x0, v0, dec)
    assert brake.state(brake.t_end + 1)[1] == 0.0
    assert brake.x_end == pytest.approx(x0 + math.copysign(v0 * v0 / (2 * dec), v0))


# ----------------------------------------------------------------------------- fuzzing

_VOCAB = ["MOV", "MOV?", "MVR", "POS", "POS?", "VEL", "VEL?", "ACC", "DEC", "SPA", "SPA?",
          "SVO", "SVO?", "RON", "RON?", "FRF", "FNL", "FPL", "FRF?", "HLT", "STP", "ONT?",
          "ERR?", "CST", "CST?", "DIO", "DIO?", "TIO?", "TMN?", "TMX?", "*IDN?", "HLP?",
          "SAI?", "CSV?", "RBT", "1", "2", "0", "3", "ALL", "0xA", "0x49", "0x36", "10", "-1",
          "1e3", "25.5", "+0001.25", "nan", "x", "\x05", "\x18", "\x07", "\x04", "\x00", "\r",
          "\xff", "\n", "\n", "\n", " "]


@settings(max_examples=400, deadline=None)
@given(chunks=st.lists(st.one_of(st.binary(max_size=40),
                                 st.lists(st.sampled_from(_VOCAB), max_size=8).map(" ".join)),
                       max_size=12),
       sleeps=st.lists(st.floats(0, 5), max_size=12))
def test_emulator_parser_never_crashes(chunks, sleeps):
    """Arbitrary input: every reply is one well-formed reply, state stays sane, and a final
    ERR? answers with a known code."""
    clock = VirtualClock()
    model = C863Model(clock, reboot_time=0.0, servo=True, referenced=True)
    replies = []
    for i, chunk in enumerate(chunks):
        data = chunk.encode("cp1252", errors="replace") if isinstance(chunk, str) else chunk
        replies += model.feed(data, wall=float(i))
        if i < len(sleeps):
            clock.sleep(sleeps[i])
    for r in replies:
        assert find_reply_end(r) == len(r), r
    replies = model.feed(b"\nERR?\n", wall=100.0)
    assert replies and int(replies[-1]) in ERROR_NAMES
    assert math.isfinite(model.physical_position())
    assert model.error == 0


@settings(max_examples=500, deadline=None)
@given(raw=st.binary(max_size=60), prefix=st.sampled_from(["", "0 1 "]))
def test_reply_parser_only_raises_protocol_error(raw, prefix):
    end = find_reply_end(raw)
    assert end == -1 or (raw[end - 1:end] == b"\n" and (end == 1 or raw[end - 2] != 0x20))
    try:
        lines = decode_reply(raw, prefix)
    except ReplyError:
        return
    assert all("\n" not in line for line in lines)


@settings(max_examples=150, deadline=None)
@given(reply=st.one_of(st.binary(max_size=40), st.binary(max_size=40).map(lambda b: b + b"\n"),
                       st.from_regex(rb"\A\x00?1=[+-]?[0-9.]{0,8}[ \n]{0,3}\Z")))
def test_driver_survives_arbitrary_reply_bytes(reply):
    """Whatever comes back to POS?, the driver returns a float or raises ReplyError /
    DeviceTimeout within its timeout."""
    fake = ScriptedSerial()
    fake.expect(*connect_script(), (b"POS? 1\n", reply))
    stage = C863Stage("z", port="x", serial_factory=fake, timeout=0.005)
    stage.connect()
    try:
        value = stage.position()
    except (ReplyError, DeviceTimeout):
        pass
    else:
        assert math.isfinite(value)


@pytest.fixture(scope="module")
def fuzz_port():
    emu = C863Emulator(reboot_time=0.0, line_timeout=0.2)
    emu.start()
    c = Client(emu.port)
    yield emu, c
    c.close()
    emu.stop()


@settings(max_examples=30, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(junk=st.binary(max_size=80))
def test_emulator_over_pty_survives_arbitrary_bytes(fuzz_port, junk):
    emu, c = fuzz_port
    c.send(junk + b"\nERR?\n*IDN?\n")
    replies = []
    while True:
        r = c.reply(timeout=2.0)
        if r.startswith(b"(c)"):
            break
        replies.append(r)
    assert replies and int(replies[-1]) in ERROR_NAMES
    assert emu.running


def test_garble_keeps_reply_framing():
    for reply in (b"1=12.5\n", b"0\n", b"\xb1\n", b"I=4 \nO=4\n"):
        g = garble(reply)
        assert find_reply_end(g) == len(g) and g != reply
        with pytest.raises(ReplyError):
            lines = decode_reply(g)
            float(lines[0].split("=")[-1])


# ----------------------------------------------------------------------------- driver + faults

@pytest.fixture
def rig(make_emu, tmp_path):
    """Driver connected over a pty (via a symlink) to an emulator on a virtual clock."""
    clock = VirtualClock()
    emu = make_emu(clock, link=tmp_path / "ttyC863", servo=True, referenced=True,
                   initial_position=10.0)
    stage = C863Stage(port=emu.port, clock=clock, timeout=0.2)
    stage.connect()
    yield emu, stage, clock
    stage.close()


def test_drop_reply_is_a_timeout_then_recovers(rig):
    emu, stage, _ = rig
    emu.inject("drop")
    with pytest.raises(DeviceTimeout):
        stage.position()
    assert stage.position() == pytest.approx(0.01)
    assert stage.stats["resyncs"] == 1


def test_garbled_reply_is_a_protocol_error_then_recovers(rig):
    emu, stage, _ = rig
    emu.inject("garble")
    with pytest.raises(ReplyError):
        stage.position()
    assert stage.position() == pytest.approx(0.01)


def test_delayed_reply_is_a_timeout_and_the_late_reply_is_discarded(rig):
    emu, stage, clock = rig
    emu.inject("delay", delay=0.3)
    with pytest.raises(DeviceTimeout):
        stage.is_moving()
    # the late "0\n" must not be taken for the reply to the next query
    stage.set_velocity(5e-3)
    stage.move_to(0.02)
    clock.sleep(1.0)
    # 10 → 20 mm at 5 mm/s, 20 mm/s²: 0.25 s (0.625 mm) accelerating, then cruising
    assert stage.position() == pytest.approx((10 + 0.625 + 5 * 0.75) / 1000, abs=1e-6)
    assert stage.is_moving() is True
    assert stage.stats["discarded_bytes"] > 0


def test_all_replies_delayed_each_call_times_out_then_recovers(rig):
    emu, stage, _ = rig
    emu.inject("delay", count=None, delay=0.3)
    for _ in range(2):
        with pytest.raises(DeviceTimeout):
            stage.position()
    emu.clear_faults()
    # the late replies still come first, then the answers to the resync: *IDN? picks the
    # identity out of them (event order), given time for the queue to drain
    stage.timeout = 5.0
    assert stage.position() == pytest.approx(0.01)
    assert stage.stats["discarded_bytes"] > 0


def test_stop_reaches_the_controller_even_when_replies_are_lost(rig):
    emu, stage, clock = rig
    stage.set_velocity(2e-3)
    stage.move_to(0.03)
    clock.sleep(0.5)
    emu.inject("drop", count=None)
    with pytest.raises(DeviceTimeout, match="STP|stop|reply"):
        stage.stop()
    assert not emu.model.moving(clock.now())
    emu.clear_faults()
    stage.stop()          # confirmed now; error 10 cleared as expected
    assert stage.error_code() == 0


def test_unplug_is_connection_lost_and_reconnect_after_replug(rig):
    emu, stage, clock = rig
    stage.set_velocity(2e-3)
    stage.move_to(0.02)
    emu.unplug()
    with pytest.raises(ConnectionLost):
        stage.position()
    assert not stage.connected
    with pytest.raises(NotReady):
        stage.is_moving()
    with pytest.raises(ConnectionLost):
        stage.connect()   # still unplugged: the link is gone
    clock.sleep(10.0)     # the controller kept moving meanwhile
    emu.replug()
    info = stage.connect()
    assert info.extra["referenced"] is True
    assert stage.position() == pytest.approx(0.02)


def test_vanished_port_during_write(rig):
    emu, stage, _ = rig
    emu.unplug()
    with pytest.raises(ConnectionLost):
        stage.set_velocity(1e-3)
    with pytest.raises(NotReady):
        stage.stop()


def test_motion_error_surfaces_when_the_move_ends_and_recover_resumes(rig):
    emu, stage, clock = rig
    stage.set_velocity(2e-3)
    stage.move_to(0.02)
    clock.sleep(0.5)
    emu.motion_error()
    with pytest.raises(MotionError) as info:
        stage.wait_until_still(clock, timeout=5)
    assert info.value.code == 1024
    with pytest.raises(MotionError) as info:  # the move is not even sent: the cause is kept
        stage.move_to(0.015)
    assert info.value.code == 1024 and "MOV not sent" in str(info.value)
    stage.recover()
    assert stage.last_recovery["first_error"] == 1024 and stage.last_recovery["can_move"]
    assert emu.model.servo and emu.model.referenced
    stage.move_to(0.015)
    stage.wait_until_still(clock, timeout=30)
    assert stage.position() == pytest.approx(0.015)


def test_controller_refusals_through_the_driver(make_emu):
    clock = VirtualClock()
    emu = make_emu(clock, initial_position=10.0)
    stage = C863Stage(port=emu.port, clock=clock, timeout=0.2)
    stage.connect()
    with pytest.raises(NotReady) as info:
        stage.move_to(0.02)           # not referenced
    assert info.value.code == 5
    stage.reference()
    emu.model.max_velocity = 1.0      # the controller's limit changed behind the driver
    with pytest.raises(LimitExceeded) as info:
        stage.set_velocity(5e-3)
    assert info.value.code == 8
    stage.close()


def test_daisy_chain_through_the_driver(make_emu):
    clock = VirtualClock()
    emu = make_emu(clock, address=5, servo=True, referenced=True, initial_position=10.0,
                   nul_prefix=True)
    stage = C863Stage(port=emu.port, clock=clock, timeout=0.2, address=5)
    stage.connect()
    assert stage.position() == pytest.approx(0.01)
    assert len(stage.query("HLP?")) > 30
    stage.set_velocity(1e-3)
    stage.move_to(0.011)
    stage.wait_until_still(clock, timeout=5)
    stage.stop()
    assert stage.position() == pytest.approx(0.011)
    assert b"\r" not in emu.rx_log
    stage.close()
    wrong = C863Stage(port=emu.port, clock=clock, timeout=0.1, address=4)
    with pytest.raises(DeviceTimeout):
        wrong.connect()


def test_negative_axis_sign_end_to_end(make_emu):
    clock = VirtualClock()
    emu = make_emu(clock, axis_sign=-1, servo=True, referenced=True, initial_position=10.0)
    stage = C863Stage(port=emu.port, clock=clock, timeout=0.2, axis_sign=-1)
    stage.connect()
    assert stage.travel_limits == (-0.05, 0.0)
    assert stage.position() == pytest.approx(-0.01) == emu.true_position()
    stage.set_velocity(2e-3)
    stage.move_to(-0.012)     # plate "down" = controller counting towards smaller values
    stage.wait_until_still(clock)
    assert emu.model.physical_position() == pytest.approx(12.0)
    stage.close()


def test_poller_thread_and_runner_share_the_driver(rig):
    emu, stage, clock = rig
    errors, positions = [], []
    stop = threading.Event()

    def poll():
        try:
            while not stop.is_set():
                positions.append(stage.position())
        except Exception as exc:  # noqa: BLE001
            errors.append(exc)

    th = threading.Thread(target=poll)
    th.start()
    try:
        for target in (0.02, 0.012, 0.03):
            stage.set_velocity(5e-3)
            stage.move_to(target)
            stage.wait_until_still(clock, timeout=30, poll=0.05)
            assert stage.on_target()
    finally:
        stop.set()
        th.join(5)
    assert not errors and len(positions) > 10
    assert all(0.0 <= p <= 0.05 for p in positions)


def test_build_rig_drives_the_emulator(make_emu):
    from rigs import build_rig

    clock = VirtualClock()
    emu = make_emu(clock, initial_position=10.0)
    rig = build_rig({"name": "c863-on-pty", "devices": {"stage": {
        "backend": "pi_c863", "port": emu.port, "timeout": 0.2, "reference_method": "FNL"}}},
        clock=clock)
    rig.connect()
    try:
        rig.stage.reference(timeout=30)
        assert rig.stage.position() == 0.0
    finally:
        rig.close()


def test_main_prints_port_and_serves(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "sim_hardware.c863_emulator", "--travel",
                             "0", "5", "--referenced", "--initial-position", "1"],
                            cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        port = proc.stdout.readline().strip()
        assert port.startswith("/dev/")
        stage = C863Stage(port=port, timeout=0.3)
        info = stage.connect()
        assert info.extra["travel_limits_mm"] == (0.0, 5.0)
        assert stage.position() == pytest.approx(0.001)
        proc.stdin.write("drop 1\nstatus\n")
        proc.stdin.flush()
        assert proc.stdout.readline().startswith("position 1.0")  # console read both lines
        with pytest.raises(DeviceTimeout):
            stage.position()
        assert stage.position() == pytest.approx(0.001)
        stage.close()
        proc.stdin.write("quit\n")
        proc.stdin.flush()
        assert proc.wait(5) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


# ----------------------------------------------------------------------------- contract

class TestC863Stage(StageContract):
    """Driver + emulator over a real pty, in virtual time (moves of many simulated seconds
    take milliseconds)."""

    @pytest.fixture
    def clock(self):
        return VirtualClock()

    @pytest.fixture
    def device(self, clock):
        emu = C863Emulator(clock, initial_position=10.0)
        emu.start()
        stage = C863Stage(port=emu.port, clock=clock, timeout=0.5)
        stage.connect()
        yield stage
        stage.close()
        emu.stop()


class TestC863StageRealTime(StageContract):
    """The same over wall time (a short 5 mm travel keeps it to a few seconds)."""

    @pytest.fixture
    def clock(self):
        return MonotonicClock()

    @pytest.fixture
    def device(self, clock):
        emu = C863Emulator(clock, travel=(0.0, 5.0), initial_position=2.5,
                           reference_position=2.5, acceleration=50.0)
        emu.start()
        stage = C863Stage(port=emu.port, clock=clock, timeout=0.5)
        stage.connect()
        yield stage
        stage.close()
        emu.stop()


# ----------------------------------------------------------------------------- every command

IDN_REPLY = b"(c)2024 Physik Instrumente (PI) GmbH & Co. KG, C-863.11, 0123456789, 01.100\n"

#: (what is sent, the exact bytes the controller answers; then ERR? reads 0 unless given)
COMMAND_BYTES = [
    (b"*IDN?\n", [IDN_REPLY]),
    (b"CSV?\n", [b"2.0\n"]),
    (b"ERR?\n", [b"0\n"]),
    (b"SAI?\n", [b"1\n"]), (b"SAI? ALL\n", [b"1\n"]), (b"SAI? all\n", [b"1\n"]),
    (b"POS?\n", [b"1=10.0000\n"]), (b"POS? 1\n", [b"1=10.0000\n"]),
    (b"MOV? 1\n", [b"1=10.0000\n"]), (b"ONT? 1\n", [b"1=1\n"]),
    (b"FRF? 1\n", [b"1=1\n"]), (b"SVO? 1\n", [b"1=1\n"]), (b"RON? 1\n", [b"1=1\n"]),
    (b"LIM? 1\n", [b"1=1\n"]), (b"LIM?\n", [b"1=1\n"]),
    (b"TRS? 1\n", [b"1=1\n"]), (b"TRS?\n", [b"1=1\n"]),
    (b"TMN? 1\n", [b"1=0.0000\n"]), (b"TMX? 1\n", [b"1=50.0000\n"]),
    (b"VEL? 1\n", [b"1=5.000000\n"]), (b"ACC? 1\n", [b"1=20.000000\n"]),
    (b"DEC? 1\n", [b"1=20.000000\n"]), (b"CST? 1\n", [b"1=M-451.1DG\n"]),
    (b"SPA? 1 0xA\n", [b"1 0xA=10.000000\n"]), (b"SPA? 1 10\n", [b"1 10=10.000000\n"]),
    (b"SPA? 1 0x49\n", [b"1 0x49=5.000000\n"]), (b"SPA? 1 0x3C\n", [b"1 0x3C=M-451.1DG\n"]),
    (b"SPA? 1 0x15\n", [b"1 0x15=50.000000\n"]), (b"SPA? 1 0x30\n", [b"1 0x30=0.000000\n"]),
    (b"SPA? 1 0x16\n", [b"1 0x16=25.000000\n"]), (b"SPA? 1 0x32\n", [b"1 0x32=0\n"]),
    (b"SPA? 1 0xE\n", [b"1 0xE=10000\n"]), (b"SPA? 1 0x36\n", [b"1 0x36=0.000100\n"]),
    (b"SRG? 1 1\n", [b"1 1=0x9000\n"]), (b"SRG?\n", [b"1 1=0x9000\n"]),
    (b"VER?\n", [b"FW_ARM: V01.100 \nFW_FPGA: V01.000\n"]),
    (b"TIO?\n", [b"I=4 \nO=4\n"]), (b"DIO? 2\n", [b"2=0\n"]),
    (b"DIO?\n", [b"1=0 \n2=0 \n3=0 \n4=0\n"]),
    (b"\x04", [b"0x9000\n"]), (b"\x05", [b"0\n"]), (b"\x07", [b"\xb1\n"]),
    # state changes answer nothing; what they changed is read back
    (b"VEL 1 2.5\nVEL? 1\n", [b"1=2.500000\n"]), (b"SPA 1 0x49 +0003.50\nVEL? 1\n",
                                                  [b"1=3.500000\n"]),
    (b"ACC 1 40\nSPA? 1 0xB\n", [b"1 0xB=40.000000\n"]),
    (b"SPA 1 0xC 30\nDEC? 1\n", [b"1=30.000000\n"]),
    (b"SPA 1 0xA 4\nVEL? 1\n", [b"1=4.000000\n"]),    # max below VEL: VEL follows
    (b"SPA 1 0x36 0.01\nSPA? 1 0x36\n", [b"1 0x36=0.010000\n"]),
    (b"CST 1 M-451.DG\nSPA? 1 0x3C\n", [b"1 0x3C=M-451.DG\n"]),
    (b"MOV 1 20\nMOV? 1\n", [b"1=20.0000\n"]), (b"MVR 1 -2.5\nMOV? 1\n", [b"1=7.5000\n"]),
    (b"SVO 1 0\nSVO? 1\n", [b"1=0\n"]), (b"RON 1 0\nRON? 1\n", [b"1=0\n"]),
    (b"DIO 3 1\nDIO? 3\n", [b"3=0\n"]),                # outputs are not wired to inputs
    (b"\x18", [], 10), (b"STP\n", [], 10), (b"HLT 1\n", [], 10), (b"HLT\n", [], 10),
    # refused: no reply at all, the code in ERR?
    (b"FOO?\n", [], 2), (b"CLR 1\n", [], 2),
    # mnemonics are not case-sensitive (MS249E p. 115)
    (b"pos? 1\n", [b"1=10.0000\n"]), (b"Vel? 1\n", [b"1=5.000000\n"]),
    (b"mov 1 20\nmov? 1\n", [b"1=20.0000\n"]), (b"csv?\n", [b"2.0\n"]),
    (b"SPA 1 0x15 60\n", [], 60), (b"SPA 1 0x3C X\n", [], 60),
    (b"SPA? 1 0x99\n", [], 54), (b"SPA? 1 0xQ\n", [], 54), (b"SRG? 1 2\n", [], 17),
    (b"LIM? 2\n", [], 15), (b"TRS? 1 1\n", [], 24), (b"VER? 1\n", [], 24),
    (b"HPA? 1\n", [], 24), (b"SPA 1 0x1 1.5\n", [], 1),
]


@pytest.mark.parametrize("case", COMMAND_BYTES, ids=lambda c: repr(c[0]))
def test_every_command_exact_bytes(case):
    """Each documented command, byte for byte, on a referenced axis at 10 mm (servo on)."""
    sent, replies, *code = case
    model = C863Model(VirtualClock(), servo=True, referenced=True, initial_position=10.0)
    assert model.feed(sent, wall=0.0) == replies
    assert model.feed(b"ERR?\n", wall=0.0) == [f"{code[0] if code else 0}\n".encode()]
    assert model.feed(b"CSV?\n", wall=0.0) == [b"2.0\n"]     # the line is still in sync


def test_help_lists_every_command_the_model_answers():
    model = C863Model(VirtualClock())
    reply = model.feed(b"HLP?\n", wall=0.0)[0]
    lines = reply.split(b" \n")
    assert lines[0] == b"The following commands are valid:" and lines[-1] == b"end of help\n"
    listed = {line.split(b" ")[0].decode() for line in lines[1:-1]}
    assert listed == {m for m, _ in COMMAND_HELP}
    for mnemonic in sorted(m for m in listed if not m.startswith("#") and m != "RBT"):
        model.feed(f"{mnemonic}\n".encode(), wall=0.0)
        assert model.feed(b"ERR?\n", wall=0.0) != [b"2\n"], mnemonic  # known, even if refused


def test_hpa_documents_every_parameter_spa_answers():
    """``HPA?`` lines: ``<PamID>=TAB<CmdLevel>TAB<MaxItem>TAB<DataType>TAB<group>TAB<text>``;
    a client reads the data type (4th field) before converting ``SPA?`` values."""
    model = C863Model(VirtualClock())
    reply = model.feed(b"HPA?\n", wall=0.0)[0]
    assert reply.startswith(b"The following parameters are valid: \n")
    assert reply.endswith(b" \nend of help\n")
    lines = reply.decode().split(" \n")[1:-1]
    types = {int(line.split("=")[0], 16): line.split()[3] for line in lines}
    assert types == {pid: p.kind for pid, p in PARAMETERS.items()}
    assert {0xA, 0x49, 0x36, 0x3F, 0x15, 0x30} <= set(types)
    for pid, kind in types.items():
        value = model.feed(f"SPA? 1 0x{pid:X}\n".encode(), wall=0.0)[0].decode()
        text = value.rstrip("\n").split("=", 1)[1]
        {"INT": int, "FLOAT": float, "CHAR": str}[kind](text)


def test_emulator_error_names_are_the_documented_ones():
    """The emulator's own error table (written separately) agrees with the driver's copy of
    MS249E section 8.7 on every code it can set."""
    for code, name in ERROR_NAMES.items():
        assert CONTROLLER_ERRORS[code][0] == name.removeprefix("PI_CNTR_"), code


def test_unplug_leaves_the_controller_moving_to_its_target(rig):
    """A real C-863 goes on with its move when the USB cable is pulled."""
    emu, stage, clock = rig
    stage.set_velocity(2e-3)
    stage.move_to(0.02)                      # 10 → 20 mm at 2 mm/s
    clock.sleep(1.0)
    emu.unplug()
    with pytest.raises(ConnectionLost):
        stage.position()
    x1 = emu.true_position()
    clock.sleep(2.0)
    assert emu.true_position() == pytest.approx(x1 + 0.004, abs=1e-9)  # still moving
    clock.sleep(10.0)
    assert emu.true_position() == pytest.approx(0.02)                   # arrived
    emu.replug()
    stage.connect()
    assert stage.position() == pytest.approx(0.02) and not stage.is_moving()


def test_reconnect_after_unplug_refuses_another_controller(make_emu, tmp_path):
    """The freed port name now leads to another controller: the driver sends it nothing
    but *IDN? and raises WrongDevice."""
    clock = VirtualClock()
    link = tmp_path / "ttyC863"
    first = make_emu(clock, link=link, servo=True, referenced=True, initial_position=10.0)
    stage = C863Stage(port=str(link), clock=clock, timeout=0.3)
    stage.connect()
    first.unplug()
    other = make_emu(clock, serial_number="0000000042", servo=True, referenced=True)
    link.symlink_to(other.pty_path)
    with pytest.raises(WrongDevice, match="0000000042"):
        stage.connect()
    assert bytes(other.rx_log) == b"*IDN?\n"
    assert not stage.connected


def test_limit_switch_through_the_driver_and_recover(rig):
    emu, stage, clock = rig
    stage.set_velocity(2e-3)
    stage.move_to(0.02)
    clock.sleep(1.0)
    emu.limit_switch()
    with pytest.raises(LimitSwitchError) as info:
        stage.wait_until_still(clock)
    assert info.value.code == 216
    stage.recover()
    assert stage.last_recovery["first_error"] == 216 and stage.last_recovery["can_move"]
    stage.move_to(0.012)
    stage.wait_until_still(clock, timeout=30)
    assert stage.position() == pytest.approx(0.012)


def test_driver_over_a_socket_url(make_emu):
    """``socket://`` (a serial-to-network adapter) through ``serial.serial_for_url``: the
    emulator serves on 127.0.0.1."""
    clock = VirtualClock()
    emu = make_emu(clock, tcp=True, servo=True, referenced=True, initial_position=10.0)
    assert emu.port.startswith("socket://127.0.0.1:")
    stage = C863Stage(port=emu.port, clock=clock, timeout=0.5)
    info = stage.connect()
    assert info.serial == emu.model.serial_number and info.extra["unsupported"] == {}
    stage.set_velocity(5e-3)
    stage.move_to(0.015)
    stage.wait_until_still(clock, timeout=30)
    assert stage.position() == pytest.approx(0.015)
    stage.halt()
    stage.stop()
    stage.close()
    stage.connect()                          # the emulator takes the client back
    assert stage.position() == pytest.approx(0.015)
    stage.close()
    assert emu.stats["connections"] == 2 and b"\r" not in emu.rx_log


def test_emulator_modules_import_nothing_from_drivers():
    """The emulator is an independent witness: none of its modules imports ``drivers``."""
    import ast

    for name in ("c863_model.py", "c863_emulator.py", "trapezoid.py"):
        tree = ast.parse((ROOT / "sim_hardware" / name).read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                modules = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                modules = [("." * node.level) + (node.module or "")]
            else:
                continue
            assert not any(m == "drivers" or m.startswith(("drivers.", "..drivers"))
                           for m in modules), (name, modules)


def test_main_serves_on_a_loopback_tcp_port():
    proc = subprocess.Popen([sys.executable, "-m", "sim_hardware.c863_emulator", "--tcp", "0",
                             "--referenced", "--serial-number", "0000000077"],
                            cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        url = proc.stdout.readline().strip()
        assert url.startswith("socket://127.0.0.1:")
        stage = C863Stage(port=url, timeout=1.0)
        assert stage.connect().serial == "0000000077"
        stage.close()
        proc.stdin.write("quit\n")
        proc.stdin.flush()
        assert proc.wait(5) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.parametrize("kwargs, match", [
    ({"tcp": True, "tcp_port": 70000}, "tcp_port"), ({"tcp": True, "tcp_port": -1}, "tcp_port"),
    ({"tcp": True, "link": "/tmp/x"}, "symlink"), ({"axis_sign": 0}, "axis_sign"),
    ({"travel": (5.0, 1.0)}, "travel"), ({"limit_switches": (3.0, 3.0)}, "limit_switches"),
    ({"max_velocity": float("nan")}, "max_velocity"), ({"address": 17}, "address"),
    ({"initial_position": 60.0}, "initial_position"), ({"acceleration": 1e6}, "acceleration"),
])
def test_bad_emulator_settings_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        C863Emulator(**kwargs)


def test_every_emulator_has_its_own_serial_number(make_emu):
    """As real controllers: a reconnect can tell another emulator from the first one."""
    a, b = make_emu(), make_emu()
    assert a.model.serial_number != b.model.serial_number
    assert len(a.model.serial_number) == 10 and a.model.serial_number.isdigit()
    assert C863Emulator(serial_number="0123456789").model.serial_number == "0123456789"
