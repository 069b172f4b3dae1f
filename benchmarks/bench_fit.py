"""Benchmark of the fits (models.fit), printed as tables.

    python -m benchmarks.bench_fit [--seeds 24] [--rate 100] [--no-rig]

1. Speed (issue 7 target: a 3·10^5-sample Protocol 1 trace fits in <= 10 s on 2 cores):
   Protocol 1 recorded on the simulated rig sim-3d (100 Hz load cell, packing = Table II set
   1a) plus 1 % force noise — 300 000 samples, every one in the fit (no decimation); SDVES
   with all six parameters free (+ the force offset), then KV, Maxwell, SLS. Prints wall
   time, model evaluations (residual + finite-difference passes over all samples), the
   optimiser's residual/Jacobian calls and the cost of one sdves_force pass over the trace.
2. Honesty of the standard errors: ``--seeds`` noise seeds (default 24) of a synthetic
   Protocol 1 trace at ``--rate`` Hz (default 100 → 3·10^5 samples) from set 1a with 1 %
   white force noise; per parameter the fraction of fits with |fitted − true| < 1, 2, 3
   standard errors (68.3 %, 95.4 %, 99.7 % expected) and the mean of z².

Single-threaded (the fit limits OpenBLAS to one thread; the numba kernels are serial).
"""
from __future__ import annotations

import argparse
import os
import platform
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

import models
from app.services.run_traces import trace_from_run
from benchmarks.timing import Stopwatch, median_wall
from models.fit import Trace, fit_model, fit_models


def p1_trace(rate: float, seed: int, params) -> tuple[Trace, np.ndarray]:
    t = np.arange(0.0, 3000.0, 1.0 / rate)
    u = np.interp(t, [0.0, 1000.0, 2000.0, 3000.0], [0.0, 0.03, 0.03, 0.0]) * 0.08815
    F = models.sdves_force(t, u, params, u_before=0.0)
    rng = np.random.default_rng(seed)
    return Trace(t, u, F + 0.01 * F.max() * rng.standard_normal(t.shape), u_before=0.0), F


def speed(no_rig: bool) -> None:
    par = models.preset("1a")
    tmp = Path(tempfile.mkdtemp(prefix="bench_fit_"))
    try:
        if no_rig:
            tr, _ = p1_trace(100.0, 0, par)
            source = "synthetic Protocol 1 (numpy path)"
        else:
            from protocols import standard
            from protocols.engine import Runner, RunOptions
            from rigs import build_rig

            rig = build_rig("sim-3d", seed=1)
            with Stopwatch() as watch:
                res = Runner(rig, standard(1), RunOptions(out_dir=tmp / "p1", seed=1)).run()
                rig.close()
            print(f"simulated run: {res.status} in {watch.wall:.1f} s")
            tr = trace_from_run(tmp / "p1", max_samples=0)   # every sample, no block means
            rng = np.random.default_rng(7)
            tr.F = tr.F + 0.01 * np.max(tr.F) * rng.standard_normal(tr.F.shape)
            source = "Protocol 1 on sim-3d + 1 % noise"
        n = tr.t.shape[0]
        models.sdves_force(tr.t, tr.u, par)   # warm up the kernels
        fit_model("kv", tr)
        one = median_wall(lambda: models.sdves_force(tr.t, tr.u, par, return_viscous=True), 5)
        print(f"\n== speed: {source}, {n} samples (all in the fit)")
        print(f"one sdves_force pass: {one * 1e3:.1f} ms ({one / n * 1e9:.0f} ns/sample)")
        print(f"{'model':8s} {'free':>4s} {'time [s]':>9s} {'evals':>6s} {'nfev':>5s} "
              f"{'njev':>5s} {'RMS [N]':>10s}  target <= 10 s")
        with Stopwatch() as watch:
            r = fit_model("sdves", tr, offsets=True)
        dt = watch.wall
        print(f"{'sdves':8s} {len(r.free):4d} {dt:9.2f} {r.n_evaluations:6d} {r.nfev:5d} "
              f"{r.njev:5d} {r.rms:10.4g}  {'OK' if dt <= 10 else 'SLOW'}")
        for name, rr in fit_models(["kv", "maxwell", "sls"], tr, offsets=True).items():
            print(f"{name:8s} {len(rr.free):4d} {rr.time:9.2f} {rr.n_evaluations:6d} "
                  f"{rr.nfev:5d} {rr.njev:5d} {rr.rms:10.4g}")
        print(r.report())
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def coverage(seeds: int, rate: float) -> None:
    par = models.preset("1a")
    names = ["a", "k", "c", "tau", "w", "b"]
    zs, times, evals = [], [], []
    for seed in range(seeds):
        tr, _ = p1_trace(rate, 1000 + seed, par)
        r = fit_model("sdves", tr, fixed={"u_c": par.u_c})
        zs.append([(r.params[k] - getattr(par, k)) / r.stderr[k] for k in names])
        times.append(r.time)
        evals.append(r.n_evaluations)
    z = np.abs(np.array(zs))
    n = tr.t.shape[0]
    print(f"\n== standard-error coverage: {seeds} seeds, Protocol 1 at {rate:g} Hz ({n} "
          f"samples), set 1a, 1 % noise, 6 free parameters")
    print(f"fit time median {np.median(times):.2f} s, max {np.max(times):.2f} s; model "
          f"evaluations median {int(np.median(evals))}")
    print(f"{'param':6s} {'|z|<1':>7s} {'|z|<2':>7s} {'|z|<3':>7s} {'mean z²':>8s}")
    for i, name in enumerate(names):
        print(f"{name:6s} {np.mean(z[:, i] < 1):7.2f} {np.mean(z[:, i] < 2):7.2f} "
              f"{np.mean(z[:, i] < 3):7.2f} {np.mean(z[:, i] ** 2):8.2f}")
    print(f"{'all':6s} {np.mean(z < 1):7.2f} {np.mean(z < 2):7.2f} {np.mean(z < 3):7.2f} "
          f"{np.mean(z ** 2):8.2f}   (expected 0.68, 0.95, 1.00, 1.0)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=24)
    ap.add_argument("--rate", type=float, default=100.0, help="coverage sampling rate, Hz")
    ap.add_argument("--no-rig", action="store_true", help="speed test on a numpy trace")
    args = ap.parse_args(argv)
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(f"python {platform.python_version()}, {os.cpu_count()} cores, load average "
          f"{load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    speed(args.no_rig)
    if args.seeds > 0:
        coverage(args.seeds, args.rate)
    return 0


if __name__ == "__main__":
    sys.exit(main())
