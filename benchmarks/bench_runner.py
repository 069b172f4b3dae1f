"""Run-engine benchmarks (issue 4).

1. Protocol 2 (56 110 s of experiment) on sim-3d with a 100 Hz force sensor, in virtual time:
   wall time and simulated seconds per wall second (target ≥ 2000× real time). Baseline in
   the same run: producing the same samples with bare numpy (noise + quantisation), so the
   ratio shows what the engine, recorder, live model and simulated physics add.
2. Real time at the USB-6211's 250 kS/s: Protocol 4 with one cycle (55 s) plus set-up, the
   virtual clock paced at real time, recording to disk: CPU share of one core (target ≤ 50 %,
   includes the simulated devices themselves), the largest lag behind real time (the sensor's
   10 s buffer would overflow past it) and the run status.

Usage: python -m benchmarks.bench_runner [--skip-realtime]
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

import protocols
from benchmarks.timing import Stopwatch
from protocols.engine import Runner, RunOptions
from rigs import build_rig


def bare_samples(n: int, block: int) -> float:
    """Wall time in s of noise + quantisation of ``n`` samples in blocks of ``block``."""
    rng = np.random.default_rng(0)
    with Stopwatch() as watch:
        for _ in range(max(1, n // block)):
            y = 1e-3 * rng.standard_normal(block)
            np.clip(np.round(y / 3e-4) * 3e-4, -10, 10)
    return watch.wall


def protocol2(tmp: Path) -> None:
    rig = build_rig("sim-3d", seed=0)
    proto = protocols.standard(2)
    runner = Runner(rig, proto, RunOptions(out_dir=tmp / "p2", progress_interval=1e9))
    with Stopwatch() as watch:
        res = runner.run()
    wall = watch.wall
    base = bare_samples(res.summary.samples, rig.force.block_size)
    simulated = res.summary.duration
    print("## Protocol 2 on sim-3d, 100 Hz, virtual time\n")
    print("| quantity | value |\n|---|---|")
    print(f"| status | {res.status} |")
    print(f"| simulated time | {simulated:.0f} s |")
    print(f"| samples recorded | {res.summary.samples} |")
    print(f"| wall time | {wall:.2f} s |")
    print(f"| simulated s per wall s | {simulated / wall:.0f} (target ≥ 2000) |")
    print(f"| baseline: bare numpy samples | {base:.3f} s |")
    print(f"| ratio engine / baseline | {wall / base:.1f} |\n")


def realtime(tmp: Path) -> None:
    rate, block = 250_000.0, 25_000
    rig = build_rig("sim-3d", seed=0,
                    overrides={"force": {"rate": rate, "block_size": block,
                                         "filter_tau": 2e-5}})
    rig.clock.speed = 1.0
    proto = protocols.standard(4, cycles=1)
    lags = []
    runner = Runner(rig, proto, RunOptions(out_dir=tmp / "rt", progress_interval=1e9),
                    block_sinks=[lambda cols, b: lags.append(rig.clock.lag())])
    with Stopwatch() as watch:
        res = runner.run()
    cpu, wall = watch.cpu, watch.wall
    buffer_s = rig.force._buffer / rate
    print("## Real time, 250 kS/s (USB-6211 maximum), Protocol 4 one cycle\n")
    print("| quantity | value |\n|---|---|")
    print(f"| status | {res.status} {res.reason} |")
    print(f"| wall time | {wall:.1f} s |")
    print(f"| samples recorded | {res.summary.samples} |")
    print(f"| CPU share of one core | {100 * cpu / wall:.0f} % (target ≤ 50 %) |")
    print(f"| largest lag behind real time | {1e3 * max(lags):.0f} ms "
          f"(buffer {buffer_s:.0f} s: {'no overflow' if max(lags) < buffer_s else 'OVERFLOW'}) |")
    print(f"| data written | {(tmp / 'rt' / 'data.bin').stat().st_size / 1e6:.0f} MB |\n")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--skip-realtime", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        protocol2(Path(d))
        if not args.skip_realtime:
            realtime(Path(d))


if __name__ == "__main__":
    main()
