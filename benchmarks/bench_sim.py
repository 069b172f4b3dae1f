"""Virtual-time throughput of the simulated 3D rig.

A 3000 s Protocol-1-like motion (ramp 1000 s to 2.645 mm, hold 1000 s, retract) with the
simulated USB-6211 at 1 kHz, driven by hand through the interfaces. Prints wall time and
simulated seconds per wall second; the baseline measured in the same run is the bare cost of
producing the same number of samples with numpy (noise + quantisation) so the ratio says how
much the physics (trajectory, SDVES stream, filter) adds.
Target (issue 3): under 3 s of wall time.

    python -m benchmarks.bench_sim
"""
from __future__ import annotations

import numpy as np

from benchmarks.timing import Stopwatch
from rigs import build_rig


def drive(rate: float = 1000.0) -> tuple[float, int, float]:
    rig = build_rig("sim-3d", seed=0)
    rig.connect()
    stage, force, clock = rig.stage, rig.force, rig.clock
    stage.reference()
    force.configure(rate=rate, block_size=int(rate // 10), calibration=2.0)
    contact = rig.settings.sim.contact_position
    stage.set_velocity(stage.max_velocity)
    stage.move_to(contact)  # start the motion at contact: 1000 s in, 1000 s hold, 1000 s out
    stage.wait_until_still(clock)
    with Stopwatch() as watch:
        t0 = clock.now()
        force.start()
        stage.set_velocity(2.645e-3 / 1000)
        stage.move_to(contact + 2.645e-3)
        t_back = t0 + 2000
        n, back = 0, False
        while clock.now() < t0 + 3000:
            n += len(force.read())
            if not back and clock.now() >= t_back:
                stage.move_to(contact)
                back = True
    return watch.wall, n, clock.now() - t0


def baseline(n: int, block: int) -> float:
    """Wall time in s of noise + quantisation of ``n`` samples in blocks of ``block``."""
    rng = np.random.default_rng(0)
    with Stopwatch() as watch:
        for _ in range(n // block):
            y = 1e-3 * rng.standard_normal(block)
            np.clip(np.round(y / 3e-4) * 3e-4, -10, 10)
    return watch.wall


def main() -> None:
    drive(100.0)  # warm up (numba cache, imports)
    wall, n, simulated = drive(1000.0)
    base = baseline(n, 100)
    print("| quantity | value |")
    print("|---|---|")
    print(f"| simulated time | {simulated:.0f} s |")
    print(f"| samples at 1 kHz | {n} |")
    print(f"| wall time | {wall:.2f} s (target < 3 s) |")
    print(f"| simulated s per wall s | {simulated / wall:.0f} |")
    print(f"| baseline (noise + quantisation only) | {base:.2f} s |")
    print(f"| ratio wall / baseline | {wall / base:.1f} |")


if __name__ == "__main__":
    main()
