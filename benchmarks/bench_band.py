"""Cost of the live prediction band, each against its baseline on the same data in the same
run:

* strain control: streaming force + exact sensitivities + σ_F against the streaming force
  alone (``SensitivityStream`` vs ``SDVESStream``);
* stress control: streaming inverse + exact displacement sensitivities + σ_u against the
  streaming inverse alone (``InverseSensitivityStream`` vs ``DisplacementStream``), on the
  force the forward model gives for the same displacement trace.

    python -m benchmarks.bench_band [--samples N] [--block B]

Everything is pushed in blocks of B samples (default 1000, 4 ms at 250 kS/s) of a non-uniform
trace with about 1500 samples per memory window; each is warmed up first (compilation
excluded), median of 3. Targets (issue 11): prediction with band <= 10x its baseline per
sample, and >= 250 kS/s on one core (the force sensor's DAQ rate; the strain camera of stress
control delivers 10 frames/s, far below it).
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from benchmarks.bench_models import trace
from benchmarks.timing import median_wall
from models import DisplacementStream, SDVESStream, preset, sdves_force
from models.sensitivities import InverseSensitivityStream, SensitivityStream

TARGET_RATIO = 10.0
TARGET_RATE = 250e3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1_000_000)
    ap.add_argument("--block", type=int, default=1000)
    args = ap.parse_args()
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    params = preset("2d-6d")
    t, u = trace(args.samples, params.tau / 1500.0)
    cov = np.diag([1e-4, (0.01 * params.k) ** 2, (0.01 * params.c) ** 2, 1.0, 1e-3, 0.0, 0.0])
    cuts = list(range(0, args.samples, args.block)) + [args.samples]
    blocks = [(t[a:b], u[a:b]) for a, b in zip(cuts[:-1], cuts[1:])]
    F = sdves_force(t, u, params, u_before=0.0)   # the imposed force of the stress case
    fblocks = [(t[a:b], F[a:b]) for a, b in zip(cuts[:-1], cuts[1:])]

    def force_only():
        s = SDVESStream(params, u_before=float(u[0]))
        for tb, ub in blocks:
            s.push(tb, ub)

    def with_band():
        s = SensitivityStream(params, cov=cov, u_before=float(u[0]))
        for tb, ub in blocks:
            s.push(tb, ub)

    def inverse_only():
        s = DisplacementStream(params)
        for tb, fb in fblocks:
            s.push(tb, fb)

    def inverse_with_band():
        s = InverseSensitivityStream(params, cov=cov)
        for tb, fb in fblocks:
            s.push(tb, fb)

    n = args.samples
    print(f"{n} samples in blocks of {args.block}, ~1500 samples per window, "
          f"load average {os.getloadavg()[0]:.2f}")
    ok = True
    for title, base, band, base_name, band_name in (
            ("strain control (forward)", force_only, with_band, "streaming force alone",
             "force + sensitivities + σ_F"),
            ("stress control (inverse)", inverse_only, inverse_with_band,
             "streaming inverse alone", "inverse + du/dθ + σ_u")):
        base()
        band()
        t_base = median_wall(base)
        t_band = median_wall(band)
        ratio = t_band / t_base
        rate = n / t_band
        print(title)
        print(f"  {base_name:28s} {1e9 * t_base / n:8.1f} ns/sample ({n / t_base:,.0f} S/s)")
        print(f"  {band_name:28s} {1e9 * t_band / n:8.1f} ns/sample ({rate:,.0f} S/s)")
        print(f"  ratio band/baseline          {ratio:8.2f}  (target <= {TARGET_RATIO:g})")
        print(f"  headroom at 250 kS/s         {rate / TARGET_RATE:8.1f}x  (target >= 1)")
        ok = ok and ratio <= TARGET_RATIO and rate >= TARGET_RATE
    print(f"load average after {os.getloadavg()[0]:.2f}")
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
