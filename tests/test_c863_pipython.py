"""PI's own Python client, PIPython, drives the C-863 emulator over a pseudo-terminal through
its pure-Python serial gateway: an independent client for the emulator (the emulator shares
no code with softrig's driver; PIPython shares none with either).

PIPython is a test-only dependency (PI's proprietary licence): softrig never imports it.
The emulator runs on wall time here (PIPython waits with wall-clock sleeps), on a 5 mm
travel with fast moves; the tests assert states and wire bytes, never durations.
"""
from __future__ import annotations

import time

import numpy as np
import pytest
from pipython import GCSDevice, GCSError, pitools
from pipython.pidevice.interfaces.piserial import PISerial
from pipython.pidevice.interfaces.pisocket import PISocket

from sim_hardware.c863_emulator import C863Emulator


def _emulator(**extra):
    """The emulator on a 5 mm travel with fast moves, started; stopped at the end."""
    emulator = C863Emulator(travel=(0.0, 5.0), initial_position=1.0, reference_position=2.5,
                            max_velocity=50.0, velocity=25.0, acceleration=500.0,
                            reference_velocity=50.0, **extra)
    emulator.start()
    try:
        yield emulator
    finally:
        emulator.stop()


def _pipython(emulator, timeout_ms=None):
    """PIPython's GCSDevice on the emulator's pty (leaving unregisters its callback)."""
    with GCSDevice(gateway=PISerial(emulator.port, 115200)) as device:
        if timeout_ms is not None:
            device.timeout = timeout_ms
        yield device


@pytest.fixture
def emu():
    yield from _emulator()


@pytest.fixture
def pidevice(emu):
    yield from _pipython(emu)


def test_connect_identifies_a_gcs2_c863(emu, pidevice):
    assert type(pidevice.gcsdevice).__name__ == "GCS2Device"
    assert pidevice.qIDN().strip() == emu.model.idn
    assert emu.model.idn.startswith("(c)2024 Physik Instrumente (PI) GmbH & Co. KG, C-863.11, ")
    # what PIPython sent while connecting: the GCS version first, every query checked
    assert bytes(emu.rx_log).startswith(b"CSV?\nERR?\n")
    assert b"*IDN?\nERR?\n" in bytes(emu.rx_log)


def test_queries_common_client_code_sends(emu, pidevice):
    assert pidevice.axes == ["1"]
    assert pidevice.qSAI_ALL() == ["1"]
    assert "MOV" in pidevice.qHLP() and "HPA?" in pidevice.qHLP()
    assert "0xA=" in pidevice.qHPA()
    # SPA? converts the value with the data type HPA? declared (FLOAT / INT / CHAR)
    assert pidevice.qSPA("1", 0xA) == {"1": {0xA: 50.0}}
    assert pidevice.qSPA("1", 0xE) == {"1": {0xE: 10000}}
    assert b"HPA?\nERR?\n" in bytes(emu.rx_log)
    assert pidevice.qTMN()["1"] == 0.0 and pidevice.qTMX()["1"] == 5.0
    assert pidevice.qLIM()["1"] is True and pidevice.qTRS()["1"] is True
    assert pidevice.qSVO()["1"] is False and pidevice.qFRF()["1"] is False
    assert pidevice.qVEL()["1"] == 25.0
    assert pidevice.qCST()["1"] == "M-451.1DG"
    assert "FW_ARM: V01.100" in pidevice.qVER()
    assert pidevice.qERR() == 0


def test_reference_then_move_then_read_back(emu, pidevice):
    pitools.startup(pidevice, refmodes=["FNL"])    # servo on, reference to the negative limit
    assert pidevice.qFRF()["1"] is True and pidevice.qSVO()["1"] is True
    assert pidevice.qPOS()["1"] == 0.0
    pidevice.MOV("1", 3.25)
    pitools.waitontarget(pidevice)
    assert pidevice.qPOS()["1"] == 3.25 and pidevice.qONT()["1"] is True
    assert pidevice.qMOV()["1"] == 3.25
    pidevice.MVR("1", -1.0)
    pitools.waitontarget(pidevice)
    assert pidevice.qPOS()["1"] == 2.25
    assert emu.model.physical_position() == pytest.approx(2.25)


def test_stop_and_halt(emu, pidevice):
    pitools.startup(pidevice, refmodes=["FRF"])
    pidevice.VEL("1", 0.5)
    pidevice.MOV("1", 4.9)
    with pytest.raises(GCSError) as info:          # STP sets error 10, PIPython raises it
        pidevice.STP()
    assert info.value.val == 10
    assert pidevice.IsMoving()["1"] is False
    x = pidevice.qPOS()["1"]
    assert 2.5 <= x < 4.9
    pidevice.MOV("1", 0.1)
    pidevice.HLT("1", noraise=True)
    pitools.waitontarget(pidevice)                 # the halted position is the new target
    assert pidevice.IsMoving()["1"] is False and pidevice.qERR() == 0
    assert 0.1 < pidevice.qPOS()["1"] <= x
    pidevice.StopAll(noraise=True)                 # #24, the single-byte stop
    assert bytes(emu.rx_log).count(b"\x18") >= 1


def test_controller_errors_reach_pipython_with_their_codes(emu, pidevice):
    with pytest.raises(GCSError) as info:          # servo off, unreferenced: error 5
        pidevice.MOV("1", 1.0)
    assert info.value.val == 5
    pitools.startup(pidevice, refmodes=["FRF"])
    with pytest.raises(GCSError) as info:          # outside TMN?..TMX?: error 7
        pidevice.MOV("1", 6.0)
    assert info.value.val == 7
    with pytest.raises(GCSError) as info:          # above SPA 0xA: error 8
        pidevice.VEL("1", 51.0)
    assert info.value.val == 8
    with pytest.raises(GCSError) as info:          # a command the C-863 does not know: 2
        pidevice.send("CLR 1")
    assert info.value.val == 2
    assert pidevice.qPOS()["1"] == 2.5             # the line stayed in sync
    emu.motion_error()
    assert pidevice.qERR() == 1024 and pidevice.qSVO()["1"] is False
    pidevice.SVO("1", True)                        # the documented way back
    pidevice.MOV("1", 2.0)
    pitools.waitontarget(pidevice)
    assert pidevice.qPOS()["1"] == 2.0


class _OnceClosingSocket(PISocket):
    """PIPython's TCP gateway, closed only once: its ``close`` shuts the socket down again
    when the device object is collected, which raises."""

    def close(self):
        if self.connected:
            super().close()


def test_pipython_over_tcp_like_a_serial_to_network_adapter():
    """PIPython's TCP gateway against the emulator served on 127.0.0.1 (the path a
    serial-to-network adapter takes; softrig's driver uses ``socket://`` for it)."""
    emulator = C863Emulator(tcp=True, travel=(0.0, 5.0), servo=True, referenced=True,
                            initial_position=1.0, max_velocity=50.0, acceleration=500.0)
    emulator.start()
    try:
        port = int(emulator.port.rsplit(":", 1)[1])
        with GCSDevice(gateway=_OnceClosingSocket("127.0.0.1", port)) as device:
            assert device.qIDN().strip() == emulator.model.idn
            device.MOV("1", 2.5)
            pitools.waitontarget(device)
            assert device.qPOS()["1"] == 2.5
            with pytest.raises(GCSError) as info:
                device.MOV("1", 9.0)
            assert info.value.val == 7
    finally:
        emulator.stop()


# ------------------------------------------------------------------ the rest of MS249E
# Every call below has a documented C-863.12 command; PIPython's reply timeout is set to
# 1 s, so a call the emulator left unanswered fails with PIPython's timeout (-7) instead of
# passing late. Pages: MS249E (C-863.12 user manual).

@pytest.fixture
def manual_emu():
    """With a finite servo bandwidth (a following error to record) and a short reboot."""
    yield from _emulator(servo_bandwidth=20.0, reboot_time=0.2)


@pytest.fixture
def pi(manual_emu):
    yield from _pipython(manual_emu, timeout_ms=1000)    # nothing may take longer than 1 s


def _in_sync(device, emu):
    """The line is in sync: the next query gets its own answer and no stale error."""
    assert device.qIDN().strip() == emu.model.idn
    assert device.qERR() == 0


def test_command_levels_unlock_protected_parameters(manual_emu, pi):
    """CCL (p. 133): level 0 at power-on; level 1 with the password makes the protected
    parameters (here the travel, 0x15) writable; a wrong password is error 56."""
    assert pi.qCCL() == 0
    with pytest.raises(GCSError) as info:
        pi.SPA("1", 0x15, 4.5)
    assert info.value.val == 60
    with pytest.raises(GCSError) as info:
        pi.CCL(1, "wrong")
    assert info.value.val == 56 and pi.qCCL() == 0
    pi.CCL(1, "advanced")
    assert pi.qCCL() == 1
    pi.SPA("1", 0x15, 4.5)
    assert pi.qSPA("1", 0x15) == {"1": {0x15: 4.5}} and pi.qTMX()["1"] == 4.5
    pi.SPA("1", 0x3C, "M-451.2DG")
    assert pi.qCST()["1"] == "M-451.2DG"
    pi.CCL(0)
    assert pi.qCCL() == 0
    _in_sync(pi, manual_emu)


def test_non_volatile_parameters_survive_a_reboot(manual_emu, pi):
    """SEP/SEP? write and read the non-volatile memory, WPA saves the volatile values into
    it, RPA loads it back, RBT boots from it (and resets the command level)."""
    assert pi.qSEP("1", 0xA) == {"1": {0xA: 50.0}}
    pi.SEP("100", "1", 0xA, 40.0)
    assert pi.qSEP("1", 0xA)["1"][0xA] == 40.0 and pi.qSPA("1", 0xA)["1"][0xA] == 50.0
    pi.RPA("1", 0xA)
    assert pi.qSPA("1", 0xA)["1"][0xA] == 40.0
    with pytest.raises(GCSError) as info:                # SEP needs its password
        pi.SEP("99", "1", 0xA, 30.0)
    assert info.value.val == 56
    pi.VEL("1", 12.5)
    pi.SPA("1", 0x3F, 0.02)                              # settling time
    pi.WPA("100")
    pi.VEL("1", 3.0)                                     # volatile only: lost at reboot
    pi.CCL(1, "advanced")
    pi.RBT()
    time.sleep(0.3)                                      # the emulator's reboot_time 0.2 s
    assert pi.qCCL() == 0
    assert pi.qVEL()["1"] == 12.5 and pi.qSPA("1", 0xA)["1"][0xA] == 40.0
    assert pi.qSPA("1", 0x3F)["1"][0x3F] == 0.02
    assert pi.qSEP("1", 0x49)["1"][0x49] == 12.5
    _in_sync(pi, manual_emu)


def test_data_recorder_settings_through_pipython(manual_emu, pi):
    """HDR?, TNR?, DRC/DRC?, RTR/RTR?, DRT/DRT? (pp. 145-157): defaults tables 1-4 =
    commanded position, current position, position error, control value of axis 1, RTR 10."""
    from pipython.pidevice.gcs2.gcs2datarectools import get_hdr_options
    recopts, trigopts, info = get_hdr_options(pi, return_additional_info=True)
    assert {1, 2, 3, 73} <= set(recopts) and {0, 1, 2} <= set(trigopts)
    assert any("1024 datapoints per table" in line for line in info)
    assert pi.qTNR() == 4
    assert pi.qDRC() == {1: ["1", 1], 2: ["1", 2], 3: ["1", 3], 4: ["1", 73]}
    assert pi.qRTR() == 10
    pi.RTR(20)
    pi.DRC(4, "1", 70)                                   # commanded velocity
    assert pi.qRTR() == 20 and pi.qDRC(4) == {4: ["1", 70]}
    pi.DRT(0, 1)                                         # any command changing position
    assert pi.qDRT() == {i: [1, "0"] for i in (1, 2, 3, 4)}
    assert pi.qDRL() == {i: 0 for i in (1, 2, 3, 4)}     # nothing recorded yet
    with pytest.raises(GCSError) as info:
        pi.DRC(5, "1", 1)
    assert info.value.val == 57
    with pytest.raises(GCSError) as info:
        pi.DRC(1, "1", 999)
    assert info.value.val == 58
    _in_sync(pi, manual_emu)


def test_the_data_recorder_records_what_the_simulated_motion_did(manual_emu, pi):
    """PIPython's own data recorder (Datarecorder: arm → move → wait → qDRR and its
    background reader) against the emulator's model: the commanded position is the profile,
    the current position the stage (profile less the servo's following error), the position
    error their difference, at the record rate; the step response of STE too."""
    from pipython import datarectools
    model = manual_emu.model
    pitools.startup(pi, refmodes=["FRF"])
    # (leaving the with-block unregisters the recorder's callback, which PIPython's
    # gateways otherwise keep calling for every later connection)
    with datarectools.Datarecorder(pi) as drec:
        drec.servotime = 50e-6      # MS249E: 50 µs servo cycle (no parameter tells it)
        drec.maxnumvalues = 1024    # HDR? says so (PIPython would probe parameters first)
        drec.options = [1, 2, 3, 73]
        drec.sources = ["1"] * 4
        drec.trigsources = datarectools.TriggerSources.POSITION_CHANGING_COMMAND_1
        drec.samplerate = 5                              # RTR 5: a point every 250 µs
        drec.numvalues = 1024
        drec.arm()
        pi.MOV("1", 3.5)
        header, data = drec.getdata(timeout=5.0)
    assert header["NDATA"] == 1024 and header["DIM"] == 4
    assert header["SAMPLE_TIME"] == pytest.approx(250e-6)
    t = model.recorder.t0 + 250e-6 * np.arange(1024)
    commanded = np.array([model.commanded_position(x) for x in t])
    real = np.array([model.physical_position(x) for x in t])
    np.testing.assert_allclose(data[0], commanded, atol=1e-6)          # 6 decimals of mm
    np.testing.assert_allclose(data[1], np.round(real / 1e-4) * 1e-4, atol=1e-6)
    np.testing.assert_allclose(data[2], np.asarray(data[0]) - data[1], atol=2e-6)
    assert data[0][0] == pytest.approx(2.5) and data[0][-1] == pytest.approx(3.5)
    assert max(np.abs(data[2])) > 10e-3              # 500 mm/s² at 20 Hz: ~30 µm of lag
    assert max(data[3]) > 0 and abs(data[3][-1]) < 1e-3 * max(data[3])  # drive, then rest
    # the step response: STE triggers the default trigger
    pi.DRT(0, 0)
    pi.STE("1", -0.5)
    time.sleep(0.3)
    n = pi.qDRL(1)[1]
    assert n == 1024
    head = pi.qDRR([1, 2], 1, n)
    while pi.bufstate is not True:
        time.sleep(0.01)
    step = pi.bufdata
    assert head["NDATA"] == n and step[0][0] == pytest.approx(3.5, abs=2e-4)
    assert step[0][-1] == pytest.approx(3.0)
    _in_sync(pi, manual_emu)


def test_trigger_on_the_next_command_as_pipython_arms_it(manual_emu, pi):
    """DRT 0 2 (next command, the trigger PIPython arms by default): the ERR? PIPython would
    send after DRT is itself that next command, so PIPython switches its error check off."""
    from pipython import datarectools
    with datarectools.Datarecorder(pi) as drec:
        drec.servotime, drec.maxnumvalues = 50e-6, 1024
        drec.options, drec.sources = [2], ["1"]
        drec.samplerate = 1
        drec.numvalues = 200
        drec.arm()                                       # DRT 0 2 0 without ERR?
        header, data = drec.getdata(timeout=5.0)
    assert header["NDATA"] == 200 and np.allclose(data[0], 0.0)    # not referenced: 0
    assert pi.qDRT(1) == {1: [0, "0"]}                   # reset after the trigger
    _in_sync(pi, manual_emu)


def test_macro_status_velocity_and_lower_case(manual_emu, pi):
    """#8 (p. 127): no macro runs; TCV? the profile's velocity; mnemonics are not
    case-sensitive (p. 115)."""
    assert pi.IsRunningMacro() is False
    pitools.waitonmacro(pi, timeout=2.0)                 # PIPython's helper over #8
    pitools.startup(pi, refmodes=["FRF"])
    pi.VEL("1", 2.0)
    pi.MOV("1", 4.5)
    time.sleep(0.05)                                     # past the 4 ms of acceleration
    assert pi.qTCV()["1"] == pytest.approx(2.0)
    pi.HLT("1", noraise=True)
    pitools.waitontarget(pi)
    assert pi.qTCV()["1"] == 0.0
    assert pi.read("pos? 1").strip() == f"1={pi.qPOS()['1']:.4f}"
    assert pi.read("*idn?").strip() == manual_emu.model.idn
    _in_sync(pi, manual_emu)


def test_unknown_commands_and_control_bytes_leave_the_line_in_sync(manual_emu, pi):
    """An unknown command sets error 2 and is not answered; a single-character command the
    C-863 does not have (#6, which PIPython's HasPosChanged sends) is ignored: PIPython times
    out on it, and the next command line is not damaged (no stale error 2 or 307)."""
    with pytest.raises(GCSError) as info:
        pi.send("XYZ 1")
    assert info.value.val == 2
    with pytest.raises(GCSError) as info:
        pi.send("XYZ?")                                   # unknown queries too
    assert info.value.val == 2
    _in_sync(pi, manual_emu)
    with pytest.raises(GCSError) as info:
        pi.HasPosChanged()
    assert info.value.val == -7                          # PIPython's COM_TIMEOUT
    _in_sync(pi, manual_emu)
    time.sleep(0.6)                                      # beyond the 0.5 s line timeout
    assert pi.qERR() == 0                                # no partial line was left (307)


def test_every_query_pipython_offers_for_the_help_list_answers(manual_emu, pi):
    """PIPython derives the calls a controller offers from its HLP? list (65 for this one):
    each query among them, called without arguments as a client would at first contact,
    returns (within the 1 s timeout) and leaves the line in sync."""
    queries = sorted(f for f in pi.funcs if f.startswith("q") or f.startswith("Is")
                     or f == "GetStatus")
    assert {"qCCL", "qHDR", "qSEP", "qTCV", "qDRR", "qDRL", "qDRT", "qDRC", "qRTR", "qTNR",
            "IsRunningMacro", "GetStatus"} <= set(queries)
    pitools.startup(pi, refmodes=["FRF"])
    pi.DRT(0, 1)
    pi.MOV("1", 3.0)                                     # something recorded for qDRR()
    pitools.waitontarget(pi)
    time.sleep(0.6)                                      # the 1024 points of RTR 10
    for name in queries:
        getattr(pi, name)()
        if name == "qDRR":
            while pi.bufstate is not True:
                time.sleep(0.01)
            assert len(pi.bufdata) == 4 and len(pi.bufdata[0]) == 1024
        _in_sync(pi, manual_emu)
