"""Sweep throughput: ``--jobs 2`` against one worker process, and the overhead per point.

Runs the same 8-point sweep (Protocol 4, 10 cycles, at 8 strains on sim-3d) three ways in one run:
directly in this process (the baseline: the points' own work), through a one-worker process
pool, and through a two-worker pool. Prints wall times, points per second, the jobs-2 speed-up
and the overhead per point (pool wall time minus the in-process time, per point).

    python -m benchmarks.bench_sweep
"""
from __future__ import annotations

import concurrent.futures as cf
import tempfile
from pathlib import Path

from app.services.sweep import plan_sweep, run_point, run_sweep
from benchmarks.timing import Stopwatch

STRAINS = "0.01,0.015,0.02,0.025,0.03,0.035,0.04,0.045"


def plan(out: Path):
    return plan_sweep("p4", "sim-3d", vary=[f"strain={STRAINS}", "cycles=10"], out=out)


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        warm = plan(root / "warm")
        run_point(warm.points[0])  # compile/load the kernels once
        with Stopwatch() as watch:
            for spec in plan(root / "direct").points:
                run_point(spec)
        direct = watch.wall
        rows = {"in-process (baseline)": direct}
        for jobs in (1, 2):
            sweep = plan(root / f"jobs{jobs}")
            with cf.ProcessPoolExecutor(jobs) as ex:
                ex.submit(run_point, warm.points[0]).result()  # warm the workers
                with Stopwatch() as watch:
                    run_sweep(sweep, ex)
                rows[f"process pool, jobs {jobs}"] = watch.wall
        n = len(warm.points)
        print(f"sweep of {n} points (Protocol 4, 10 cycles, sim-3d)")
        print(f"  {'':24s} {'wall s':>8s} {'points/s':>9s}")
        for name, sec in rows.items():
            print(f"  {name:24s} {sec:8.2f} {n / sec:9.2f}")
        one, two = rows["process pool, jobs 1"], rows["process pool, jobs 2"]
        print(f"  speed-up jobs 2 / jobs 1: {one / two:.2f}x")
        print(f"  overhead per point (jobs 1 - in-process): {1e3 * (one - direct) / n:.0f} ms")


if __name__ == "__main__":
    main()
