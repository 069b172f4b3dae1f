"""Benchmarks of the model core, printed as a table.

    python benchmarks/bench_models.py [--samples N]

* batch ``sdves_force`` on N (default 10^7) non-uniform samples with ~1500 samples per window:
  samples/s and the ratio to ``np.cumsum`` on an array of the same length, timed in the same
  run (both warmed up first; median of 3);
* cost per sample for 10, 10^3 and 10^5 samples per window (should stay flat);
* ``SDVESStream`` in blocks of 100 samples: per-sample cost against the batch call on the same
  data;
* the classic models (Kelvin–Voigt, Maxwell, SLS): samples/s.

Targets (issue 2): >= 2e7 samples/s, <= 10x cumsum, stream <= 3x batch. Single-threaded
numba kernels; the first run of a fresh checkout also compiles them (excluded by the warm-up).
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

try:
    import models  # noqa: F401
except ImportError:  # not installed: run from the checkout
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from models import (SDVESStream, kv_force, maxwell_force, preset, sdves_force,  # noqa: E402
                    sls_force)


def median_time(fn, reps: int = 3) -> float:
    """Median wall time in s of ``reps`` calls (call fn once before to warm up)."""
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def trace(n: int, mean_step: float, seed: int = 1):
    """Non-uniform grid (steps uniform in [0.5, 1.5]·mean_step) and a positive, noisy,
    slowly cycling displacement in m."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.5, 1.5, n) * mean_step)
    period = 3000.0 * mean_step
    u = 1.5e-3 + 1.0e-3 * np.sin(2 * np.pi * t / period) + 1e-6 * rng.standard_normal(n)
    return t, u


def stream_time(t, u, params, block: int) -> float:
    def run():
        s = SDVESStream(params, u_before=float(u[0]))
        push = s.push
        for i in range(0, t.shape[0], block):
            push(t[i:i + block], u[i:i + block])
    run_small = SDVESStream(params, u_before=float(u[0]))
    run_small.push(t[:block], u[:block])                  # warm-up
    return median_time(run)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=float, default=1e7, help="samples in the batch runs")
    ap.add_argument("--stream-samples", type=float, default=2e6,
                    help="samples in the streaming comparison")
    args = ap.parse_args(argv)
    n = int(args.samples)
    n_stream = int(args.stream_samples)
    base = preset("1a")                                  # Table II, τ = 1500 s
    rows = []

    print(f"# softrig model benchmarks — {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, Python {platform.python_version()}, NumPy {np.__version__}")
    print(f"# {n:.3g} samples per batch run, median of 3 after warm-up\n")

    # --- batch against cumsum, ~1500 samples per window
    t, u = trace(n, 1.0)
    p = base.replace(tau=1500.0)
    sdves_force(t[:100_000], u[:100_000], p)             # compile / load cache, warm caches
    np.cumsum(u)
    t_cumsum = median_time(lambda: np.cumsum(u))
    t_batch = median_time(lambda: sdves_force(t, u, p))
    rate = n / t_batch
    rows.append(("sdves_force batch, ~1500 samples/window", f"{rate:.3g}",
                 f"{1e9 * t_batch / n:.1f}", f"{t_batch / t_cumsum:.2f}× cumsum",
                 ">= 2e7/s, <= 10×", "ok" if rate >= 2e7 and t_batch / t_cumsum <= 10 else
                 "MISSED"))
    rows.append(("np.cumsum (same length, same run)", f"{n / t_cumsum:.3g}",
                 f"{1e9 * t_cumsum / n:.1f}", "1×", "", ""))

    # --- cost per sample against samples per window
    per = []
    for spw in (10, 1_000, 100_000):
        q = base.replace(tau=float(spw))
        sdves_force(t[:1000], u[:1000], q)
        dt = median_time(lambda: sdves_force(t, u, q))
        per.append(dt / n)
        rows.append((f"sdves_force batch, {spw:g} samples/window", f"{n / dt:.3g}",
                     f"{1e9 * dt / n:.1f}", "", "flat", ""))
    flat = max(per) / min(per)
    rows[-1] = rows[-1][:4] + ("flat", f"max/min {flat:.2f}")

    # --- streaming in blocks of 100
    ts, us = t[:n_stream], u[:n_stream]
    t_b = median_time(lambda: sdves_force(ts, us, p))
    t_s = stream_time(ts, us, p, 100)
    ratio = t_s / t_b
    rows.append((f"SDVESStream, blocks of 100 ({n_stream:.2g} samples)", f"{n_stream / t_s:.3g}",
                 f"{1e9 * t_s / n_stream:.1f}", f"{ratio:.2f}× batch", "<= 3×",
                 "ok" if ratio <= 3 else "MISSED"))

    # --- classic models
    for name, fn, pars in (("kv_force", kv_force, (2e3, 50.0)),
                           ("maxwell_force", maxwell_force, (2e3, 50.0)),
                           ("sls_force", sls_force, (1e3, 2e3, 50.0))):
        fn(t[:1000], u[:1000], *pars)
        dt = median_time(lambda: fn(t, u, *pars))
        rate = n / dt
        rows.append((name, f"{rate:.3g}", f"{1e9 * dt / n:.1f}", "", ">= 2e7/s",
                     "ok" if rate >= 2e7 else "MISSED"))

    head = ("benchmark", "samples/s", "ns/sample", "ratio", "target", "status")
    widths = [max(len(str(r[i])) for r in rows + [head]) for i in range(len(head))]
    line = "| " + " | ".join(h.ljust(w) for h, w in zip(head, widths)) + " |"
    print(line)
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    for r in rows:
        print("| " + " | ".join(str(c).ljust(w) for c, w in zip(r, widths)) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
