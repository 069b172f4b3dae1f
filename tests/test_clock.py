"""Rig clocks: virtual time jumps, paced virtual time, monotonic clock."""
import math
import threading
import time

import pytest

from drivers.clock import MonotonicClock, VirtualClock


def test_virtual_clock_jumps_and_never_goes_back():
    clock = VirtualClock()
    wall = time.monotonic()
    clock.sleep(3600.0)
    assert clock.now() == 3600.0
    clock.sleep_until(10.0)
    assert clock.now() == 3600.0
    assert time.monotonic() - wall < 0.5
    with pytest.raises(ValueError):
        clock.sleep_until(math.nan)


def test_paced_virtual_clock_absorbs_work_between_waits():
    clock = VirtualClock(speed=10.0)
    wall = time.monotonic()
    for _ in range(10):
        time.sleep(0.01)          # work between waits
        clock.sleep(0.1)          # 0.1 s rig time = 0.01 s wall at ×10
    elapsed = time.monotonic() - wall
    assert clock.now() == pytest.approx(1.0)
    assert 0.09 < elapsed < 0.2   # ~0.1 s: the work was absorbed, not added
    assert clock.lag() < 0.05


def test_speed_must_be_positive():
    with pytest.raises(ValueError):
        VirtualClock(speed=0.0)


def test_virtual_clock_thread_safe():
    clock = VirtualClock()
    threads = [threading.Thread(target=lambda k=k: [clock.sleep_until(k + i) for i in range(1000)])
               for k in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert clock.now() == 1002.0


def test_monotonic_clock_sleeps():
    clock = MonotonicClock()
    t0 = clock.now()
    clock.sleep(0.05)
    assert clock.now() - t0 >= 0.049
