"""CPU of the simulated rigs' run loops (issue s4).

1. Protocol 1 (3000 s) on sim-3d and Protocol 8 (3000 s) on sim-2d, each with the live model
   the CLI runs with (the simulated packing's own parameters), in virtual time: CPU seconds
   of ``Runner.run()``, and per force chunk (P1: ``TRIP_CHUNK`` = 0.1 s, 10 samples at
   100 Hz) or per stress tick (P8: one setpoint and one pressure reading at 50 Hz).
2. One force chunk on its own: CPU per ``SimForceSensor.read()`` of 10 samples while the
   stage moves (trajectory, SDVES packing, filter, noise, quantisation).
3. Baseline measured in the same run: bare numpy work of the same sample count (noise and
   quantisation of P1's samples in chunks of 10), so the ratios can be compared between runs
   on a busy machine.

CPU is ``time.process_time`` (the process's own CPU, not wall time). Prints figures only.
Usage: python -m benchmarks.bench_sim_loops [--repeat N]
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

import protocols
from app.services.live_model import FittedLiveModel
from app.services.model_source import resolve_model
from benchmarks.timing import Stopwatch
from protocols.engine import TRIP_CHUNK, Runner, RunOptions
from rigs import build_rig

RUNS = (("p1", "sim-3d"), ("p8", "sim-2d"))


def run_cpu(protocol: str, rig_name: str, out: Path) -> tuple[float, dict]:
    """CPU seconds of one run as ``softrig run`` makes it (live model, progress events)."""
    rig = build_rig(rig_name, seed=0)
    proto = protocols.load_protocol(protocol)
    live = FittedLiveModel(resolve_model(None, rig.name, rig.settings.sim, proto, out.parent),
                           protocol=proto)
    options = RunOptions(out_dir=out, live_model=live,
                         progress_interval=max(proto.duration / 500.0, 0.1))
    rig.connect()
    with Stopwatch() as watch:
        res = Runner(rig, proto, options).run()
    rig.close()
    assert res.status == "completed", res.reason
    return watch.cpu, res.summary


def chunk_cpu(n: int = 3000) -> float:
    """CPU seconds per 0.1 s force read (10 samples at 100 Hz) on a stage in cruise."""
    rig = build_rig("sim-3d", seed=0)
    rig.connect()
    stage, force = rig.stage, rig.force
    stage.reference()
    contact = rig.settings.sim.contact_position
    stage.set_velocity(stage.max_velocity)
    stage.move_to(contact)
    stage.wait_until_still(rig.clock)
    force.configure(rate=100.0, block_size=int(round(100.0 * TRIP_CHUNK)), calibration=2.0)
    stage.set_velocity(1e-6)
    stage.move_to(contact + 2e-3)
    force.start()
    with Stopwatch() as watch:
        for _ in range(n):
            force.read()
    rig.close()
    return watch.cpu / n


def bare_numpy(samples: int, chunk: int = 10) -> float:
    """CPU seconds of noise + quantisation of ``samples`` samples in chunks of ``chunk``."""
    rng = np.random.default_rng(0)
    with Stopwatch() as watch:
        for _ in range(max(1, samples // chunk)):
            y = 1e-3 * rng.standard_normal(chunk)
            np.minimum(np.maximum(np.round(y / 3e-4) * 3e-4, -10.0), 10.0)
    return watch.cpu


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=1, help="measured repetitions (min taken)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        for protocol, rig_name in RUNS:   # warm-up: imports and the compiled kernels
            run_cpu(protocol, rig_name, Path(d) / f"warm-{protocol}")
        cpu: dict[str, list[float]] = {p: [] for p, _ in RUNS}
        chunk, base = [], []
        samples = {}
        for i in range(args.repeat):    # interleaved, so that load changes hit every figure
            for protocol, rig_name in RUNS:
                c, summary = run_cpu(protocol, rig_name, Path(d) / f"{protocol}-{i}")
                cpu[protocol].append(c)
                samples[protocol] = summary.samples
            chunk.append(chunk_cpu())
            base.append(bare_numpy(30_000 * 10))
    b = min(base)
    p1, p8 = min(cpu["p1"]), min(cpu["p8"])
    print("## Simulated run loops, CPU (min of", args.repeat, "repetition(s))\n")
    print("| quantity | CPU | ratio to baseline |\n|---|---|---|")
    print(f"| P1 on sim-3d, live model ({samples['p1']} samples) | {p1:.2f} s | {p1 / b:.1f} |")
    print(f"| P1 per force chunk (the whole run / 30 000 chunks of {TRIP_CHUNK} s) "
          f"| {p1 / 30_000 * 1e6:.0f} µs | |")
    print(f"| P8 on sim-2d, live model | {p8:.2f} s | {p8 / b:.1f} |")
    print(f"| P8 per stress tick (the whole run / 150 000 ticks at 50 Hz) "
          f"| {p8 / 150_000 * 1e6:.1f} µs | |")
    print(f"| one force read, 10 samples, stage in cruise | {min(chunk) * 1e6:.0f} µs "
          f"| {min(chunk) / (b / 30_000):.1f} |")
    print(f"| baseline: bare numpy, 300 000 samples in chunks of 10 | {b:.3f} s | 1 |\n")


if __name__ == "__main__":
    main()
