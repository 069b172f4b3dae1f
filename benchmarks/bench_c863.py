"""POS? round trips per second: the real C-863 driver against the GCS emulator on a pty.

Run:  python -m benchmarks.bench_c863 [--seconds 0.4] [--rounds 5]

Prints, for the same run and machine:
- baseline: a bare pty round trip (pyserial client writes ``POS? 1\\n``, an echo thread on the
  master answers a fixed ``1=10.0000\\n``; no GCS parsing, no driver);
- driver + emulator: ``C863Stage.position()``, ``is_moving()`` (#5) and ``move_to`` (MOV + ERR?);
and each as a ratio to the baseline. Baseline and driver figures alternate in short rounds and
the ratio is paired within each round, so that a change of machine load affects both alike.
The real controller does about 400 POS?/s at 115200 baud
(HARDWARE.md: median 2.6 ms), so the emulator path must stay well above that.

Then the fault timings that the tests no longer assert (they check behaviour, not time):
a dropped reply (``DeviceTimeout`` after ``timeout`` s, as a ratio to ``timeout``), the
first exchange after it (resynchronisation, in baseline round trips), a query the controller
refuses (answered by the ``ERR?`` sent behind it: no timeout), and a whole ``connect`` (in
baseline round trips).
"""
from __future__ import annotations

import argparse
import os
import select
import statistics
import sys
import threading
import tty

import serial

from benchmarks.timing import Stopwatch, interleaved, paired_ratios
from drivers.clock import MonotonicClock
from drivers.errors import DeviceTimeout, ReplyError
from drivers.pi_c863 import C863Stage
from sim_hardware.c863_emulator import C863Emulator

REPLY = b"1=10.0000\n"


def _echo_server(master: int, stop: threading.Event) -> None:
    buf = bytearray()
    while not stop.is_set():
        ready, _, _ = select.select([master], [], [], 0.05)
        if not ready:
            continue
        buf += os.read(master, 4096)
        while b"\n" in buf:
            _, _, rest = bytes(buf).partition(b"\n")
            buf[:] = rest
            os.write(master, REPLY)


def rate(fn, seconds: float) -> float:
    """Calls of ``fn`` per second (wall time) over about ``seconds`` s (after a short
    warm-up)."""
    for _ in range(50):
        fn()
    n = 0
    with Stopwatch() as watch:
        while True:
            for _ in range(100):
                fn()
            n += 100
            dt = watch.elapsed()
            if dt >= seconds:
                return n / dt


class Baseline:
    """A bare pty round trip: pyserial writes ``POS? 1\\n``, an echo thread answers REPLY."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=_echo_server, args=(self.master, self.stop),
                                       daemon=True)
        self.thread.start()
        self.ser = serial.Serial(os.ttyname(self.slave), 115200, timeout=0.05)

    def round_trip(self) -> None:
        self.ser.write(b"POS? 1\n")
        got = b""
        while not got.endswith(b"\n"):
            n = self.ser.in_waiting
            got += self.ser.read(n if n else 1)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(1)
        self.ser.close()
        os.close(self.master)
        os.close(self.slave)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=0.4, help="measuring time per figure "
                   "and round")
    p.add_argument("--rounds", type=int, default=5, help="alternating rounds (medians are "
                   "reported, ratios are paired within a round)")
    args = p.parse_args(argv)
    clock = MonotonicClock()
    base = Baseline()
    emu = C863Emulator(clock, servo=True, referenced=True, initial_position=10.0)
    emu.start()
    stage = C863Stage(port=emu.port, clock=clock, timeout=1.0)
    stage.connect()
    targets = iter(range(10**12))
    figures = {
        "POS? via C863Stage.position()": stage.position,
        "#5 via C863Stage.is_moving()": stage.is_moving,
        "MOV+ERR? via C863Stage.move_to()": lambda: stage.move_to(
            0.01 + (next(targets) % 2) * 1e-6),
    }
    try:        # rate() warms each figure up itself
        rates = interleaved({"baseline": base.round_trip, **figures}, args.rounds,
                            lambda fn: rate(fn, args.seconds), warm_up=False)
    finally:
        stage.close()
        emu.stop()
        base.close()
    ratios = {name: paired_ratios(rates[name], rates["baseline"]) for name in figures}
    med = statistics.median
    print(f"{args.rounds} alternating rounds of {args.seconds} s; medians "
          f"(os.cpu_count() = {os.cpu_count()}, load average {os.getloadavg()[0]:.1f})")
    print(f"  {'baseline pty round trip (no GCS)':34s} {med(rates['baseline']):8.0f} /s")
    for name in figures:
        print(f"  {name:34s} {med(rates[name]):8.0f} /s   ratio to baseline "
              f"{med(ratios[name]):.2f} (range {min(ratios[name]):.2f}-{max(ratios[name]):.2f})")
    print(f"  {'real C-863.11 at 115200 baud':34s}     ~400 /s   (HARDWARE.md: 2.6 ms median)")
    fault_timings(1.0 / med(rates["baseline"]))
    return 0


def _seconds(fn, expect: type[BaseException] | None = None) -> float:
    """Wall time in s of one call of ``fn``, which may raise ``expect`` (the fault timed)."""
    with Stopwatch() as watch:
        try:
            fn()
        except BaseException as exc:  # noqa: BLE001 - the expected fault is part of the figure
            if expect is None or not isinstance(exc, expect):
                raise
    return watch.wall


def fault_timings(round_trip: float, timeout: float = 0.2, repeats: int = 5) -> None:
    """Print the fault timings (medians of ``repeats``) against ``timeout`` and the bare pty
    ``round_trip`` (s) measured above."""
    emu = C863Emulator(MonotonicClock(), servo=True, referenced=True, initial_position=10.0)
    emu.start()
    stage = C863Stage(port=emu.port, timeout=timeout)
    try:
        connect = [_seconds(stage.connect) for _ in range(repeats)]
        dropped, resync, refused = [], [], []
        for _ in range(repeats):
            emu.inject("drop")
            dropped.append(_seconds(stage.position, DeviceTimeout))
            resync.append(_seconds(stage.position))
            refused.append(_seconds(lambda: stage.query("XYZ?"), ReplyError))
    finally:
        stage.close()
        emu.stop()
    med = statistics.median
    print(f"fault timings (timeout {timeout} s; medians of {repeats}):")
    print(f"  {'dropped reply -> DeviceTimeout':34s} {med(dropped):8.3f} s   "
          f"ratio to timeout {med(dropped) / timeout:.2f}")
    print(f"  {'next exchange (resync + POS?)':34s} {med(resync) * 1e3:8.2f} ms  "
          f"{med(resync) / round_trip:.1f} round trips")
    print(f"  {'refused query (ERR? behind it)':34s} {med(refused) * 1e3:8.2f} ms  "
          f"{med(refused) / round_trip:.1f} round trips (no timeout)")
    print(f"  {'connect (all queries)':34s} {med(connect) * 1e3:8.2f} ms  "
          f"{med(connect) / round_trip:.1f} round trips")


if __name__ == "__main__":
    sys.exit(main())
