"""The parts of PI's C-863.12 manual (MS249E) the emulator added for issue 23, byte for byte
on the model (virtual time, no I/O): command levels (CCL, p. 133), non-volatile parameters
(SEP/SEP?/WPA/RPA, kept across RBT), the data recorder (DRC/DRT/RTR/DRL?/DRR?/HDR?, pp.
145-157 and 185; the GCS array header of DRR?), #8 (p. 127), case-insensitive mnemonics
(p. 115), control bytes the C-863 does not have; and the servo's following error in
closed form against a numerical integration of its differential equation (scipy)."""
from __future__ import annotations

import numpy as np
import pytest

from drivers.clock import VirtualClock
from sim_hardware.c863_model import C863Model
from sim_hardware.servo_loop import ErrorState, ServoSpan, next_start
from sim_hardware.trapezoid import plan_move


def model(**kw):
    kw.setdefault("servo", True)
    kw.setdefault("referenced", True)
    kw.setdefault("initial_position", 10.0)
    clock = VirtualClock()
    return C863Model(clock, **kw), clock


def ask(m, line: bytes) -> list[bytes]:
    return m.feed(line, wall=0.0)


def err(m) -> int:
    return int(ask(m, b"ERR?\n")[0])


def test_command_level_and_its_password():
    m, _ = model()
    assert ask(m, b"CCL?\n") == [b"0\n"]
    assert ask(m, b"SPA 1 0x15 40\n") == [] and err(m) == 60       # protected at level 0
    assert ask(m, b"CCL 1 secret\n") == [] and err(m) == 56
    assert ask(m, b"CCL 1\n") == [] and err(m) == 56
    assert ask(m, b"CCL 2 ADVANCED\n") == [] and err(m) == 17
    assert ask(m, b"CCL 1 advanced\nCCL?\n") == [b"1\n"]
    assert ask(m, b"SPA 1 0x15 40\nTMX? 1\n") == [b"1=40.0000\n"]
    assert ask(m, b"MOV 1 45\n") == [] and err(m) == 7               # the new travel holds
    assert ask(m, b"CCL 0\nSPA 1 0x15 45\n") == [] and err(m) == 60
    lines = ask(m, b"HPA?\n")[0].decode().split(" \n")
    levels = {int(x.split("=")[0], 16): int(x.split("\t")[1]) for x in lines[1:-1]}
    assert levels[0x15] == 1 and levels[0x49] == 0      # HPA? gives the level to write


def test_non_volatile_parameters_across_reboot():
    m, clock = model()
    assert ask(m, b"SEP? 1 0xA\n") == [b"1 0xA=10.000000\n"]
    assert ask(m, b"SEP 100 1 0xA 8\nSEP? 1 0xA\nSPA? 1 0xA\n") == [
        b"1 0xA=8.000000\n", b"1 0xA=10.000000\n"]
    assert ask(m, b"SEP 1 1 0xA 8\n") == [] and err(m) == 56          # wrong password
    assert ask(m, b"SEP 100 1 0x15 8\n") == [] and err(m) == 60       # protected
    assert ask(m, b"VEL 1 2.5\nWPA 100\nVEL 1 4\nRPA 1 0x49\nVEL? 1\n") == [b"1=2.500000\n"]
    ask(m, b"VEL 1 3\nRBT\n")
    assert ask(m, b"VEL? 1\n") == []                    # deaf while rebooting (wall time)
    # WPA saved every volatile value, 0xA's 10 over the 8 SEP had written
    assert m.feed(b"VEL? 1\nSPA? 1 0xA\n", wall=10.0) == [b"1=2.500000\n",
                                                           b"1 0xA=10.000000\n"]


def test_data_recorder_header_and_values_byte_for_byte():
    """DRR? after a move on an ideal servo (the stage is the profile): the GCS array header
    (MS249E p. 185 / PIPython's reader: '# key = value' lines up to '# END_HEADER', every line
    but the last ending in space + LF), then one line per point."""
    m, clock = model(acceleration=20.0, max_velocity=10.0)
    assert ask(m, b"DRC? 1\nDRC?\n") == [b"1=1 1\n", b"1=1 1 \n2=1 2 \n3=1 3 \n4=1 73\n"]
    assert ask(m, b"DRT? 1\nRTR?\nTNR?\n") == [b"1=0 0\n", b"10\n", b"4\n"]
    assert ask(m, b"DRL? 1\n") == [b"1=0\n"]
    assert ask(m, b"DRR? 1 1 1\n") == [] and err(m) == 77                # nothing recorded
    ask(m, b"RTR 2000\nDRT 0 1 0\nMOV 1 11\n")                             # 0.1 s a point
    clock.sleep(0.25)
    assert ask(m, b"DRL? 1\n") == [b"1=3\n"]
    reply = ask(m, b"DRR? 1 3 1 2\n")[0].decode()
    header, body = reply.split("# END_HEADER \n")
    assert header.splitlines() == [
        "# REM C-863 ", "# ", "# VERSION = 1 ", "# TYPE = 1 ", "# SEPARATOR = 32 ",
        "# DIM = 2 ", "# SAMPLE_TIME = 0.100000 ", "# NDATA = 3 ", "# ",
        "# NAME0 = Commanded Position of Axis AXIS:1 ",
        "# NAME1 = Real Position of Axis AXIS:1 "]
    traj = plan_move(0.0, 10.0, 0.0, 11.0, 5.0, 20.0, 20.0)
    expected = [traj.state(t)[0] for t in (0.0, 0.1, 0.2)]
    rows = [[float(x) for x in line.split()] for line in body.split(" \n")]
    assert np.allclose([r[0] for r in rows], expected, atol=1e-6)
    assert np.allclose([r[1] for r in rows], np.round(np.array(expected) / 1e-4) * 1e-4,
                       atol=1e-6)
    assert body.endswith("\n") and not body.endswith(" \n")
    assert ask(m, b"DRR? 1 3 5\n") == [] and err(m) == 57              # no table 5
    assert ask(m, b"DRC 4 1 0\nDRR? 1 1 4\n") == [] and err(m) == 78   # table 4 is off
    assert ask(m, b"DRC 1 2 1\n") == [] and err(m) == 59               # no axis 2
    ask(m, b"RBT\n")                                    # volatile: defaults after a reboot
    assert m.feed(b"RTR?\nDRL? 1\n", wall=10.0) == [b"10\n", b"1=0\n"]


def test_hdr_lists_what_the_recorder_takes():
    m, _ = model()
    text = ask(m, b"HDR?\n")[0].decode()
    lines = text.split(" \n")
    assert lines[0] == "#RecordOptions" and lines[-1] == "end of help\n"
    options = [int(x.split("=")[0]) for x in lines[1:lines.index("#TriggerOptions")]]
    for option in options:
        assert ask(m, f"DRC 1 1 {option}\n".encode()) == [] and err(m) == 0
    assert ask(m, b"DRC 1 1 5\n") == [] and err(m) == 58               # not recordable here


def test_single_character_commands_and_unknown_control_bytes():
    m, _ = model()
    assert ask(m, b"\x08") == [b"0\n"]                  # #8: no macro is running (p. 127)
    # #6 and other control bytes the C-863 does not have are dropped, even mid-line
    assert ask(m, b"\x06PO\x01S? 1\n") == [b"1=10.0000\n"] and err(m) == 0
    assert ask(m, b"\x06") == [] and m.partial_deadline() is None       # no partial line
    assert ask(m, b"pOs? 1\n*idn?\n")[0] == b"1=10.0000\n"            # p. 115


def test_ste_and_the_default_trigger_record_a_step():
    m, clock = model()
    ask(m, b"RTR 200\nSTE 1 0.5\n")                     # default trigger: STE
    clock.sleep(1.0)
    assert ask(m, b"DRL? 1\nMOV? 1\n") == [b"1=101\n", b"1=10.5000\n"]   # t = 0, 0.01 .. 1 s


def test_following_error_matches_the_differential_equation():
    """e'' + 2ω e' + ω² e = r''(t) along a trapezoid, from a non-zero start state, against
    scipy's integrator (rtol 1e-10)."""
    from scipy.integrate import solve_ivp
    traj = plan_move(0.0, 0.0, 0.0, 1.0, 10.0, 200.0, 100.0)
    span = ServoSpan(traj, ErrorState(0.001, -0.05), 20.0)
    w = 2 * np.pi * 20.0

    def rhs(t, y):
        return [y[1], traj.acceleration(t) - 2 * w * y[1] - w * w * y[0]]

    ts = np.linspace(0.0, traj.t_end + 0.3, 301)
    sol = solve_ivp(rhs, (0.0, ts[-1]), [0.001, -0.05], t_eval=ts, max_step=2e-4,
                    rtol=1e-10, atol=1e-14)
    ours = np.array([[span.error(t).e, span.error(t).de] for t in ts])
    np.testing.assert_allclose(ours[:, 0], sol.y[0], atol=1e-9)
    np.testing.assert_allclose(ours[:, 1], sol.y[1], atol=1e-6)
    # the stage neither jumps nor changes speed when a new trajectory takes over
    stop = plan_move(0.1, traj.state(0.1)[0], 0.0, 0.2, 10.0, 200.0, 100.0)
    after = ServoSpan(stop, next_start(span, 0.1, stop), 20.0)
    assert after.actual(0.1)[0] == pytest.approx(span.actual(0.1)[0], abs=1e-12)
    assert after.actual(0.1)[1] == pytest.approx(span.actual(0.1)[1], abs=1e-9)


def test_the_servo_lags_and_settles_on_target():
    m, clock = model(servo_bandwidth=10.0, acceleration=100.0, max_velocity=10.0)
    ask(m, b"MOV 1 12\n")
    clock.sleep(0.05)
    lag = m.commanded_position() - m.physical_position()
    assert lag > 0.005                                  # behind while accelerating
    assert ask(m, b"ONT? 1\n") == [b"1=0\n"]
    clock.sleep(2.0)
    assert ask(m, b"ONT? 1\nPOS? 1\n") == [b"1=1\n", b"1=12.0000\n"]
