"""PLM packing truth: error against a 40-digit reference and cost per sample, as ratios.

Prints (1) the largest error of the PLM force against the 40-digit segment-by-segment
reference of tests/test_plm.py on graded non-uniform grids, stiff modes and extreme exponents
(relative to max|F|), and (2) the forward, contact and inverse cost per sample on 10⁶ samples
against the SDVES batch kernel measured in the same run (each the best of 3 wall times).

    python -m benchmarks.bench_plm
"""
from __future__ import annotations

import numpy as np

import models
from benchmarks.timing import best_of
from models.plm import PLMParams, plm_displacement_from_force, plm_force
from tests.test_plm import LAB, graded_trace, reference_force


def main() -> None:
    print("PLM error against the 40-digit reference (max |F - ref| / max |ref|)")
    cases = {"lab 3D set (22 modes)": {}, "a=0.5, b=0": dict(a=0.5, b=0.0),
             "a=8, b=10": dict(a=8.0, b=10.0), "k=1e14": dict(k=1e14),
             "theta 1e-9..1e-6 s (stiff)": dict(theta_min=1e-9, theta_max=1e-6),
             "theta 1e8..1e12 s (springs)": dict(theta_min=1e8, theta_max=1e12)}
    for name, change in cases.items():
        p = PLMParams.power_law(**{**LAB, **change})
        worst = 0.0
        for seed in range(3):
            t, u = graded_trace(n=50, seed=seed)
            F = plm_force(t, u, p, u_before=0.0)
            ref = reference_force(t, u, p, u_before=0.0)
            worst = max(worst, float(np.max(np.abs(F - ref)) / np.max(np.abs(ref))))
        print(f"  {name:32s} {worst:.2e}")
    n = 1_000_000
    t = np.cumsum(np.random.default_rng(0).uniform(0.005, 0.015, n))
    u = 2.6e-3 * 0.5 * (1 - np.cos(2 * np.pi * t / 300.0))
    p = PLMParams.power_law(**LAB)
    sdves = models.preset("1a")
    models.sdves_force(t[:100], u[:100], sdves)
    plm_force(t[:100], u[:100], p)
    plm_displacement_from_force(t[:100], np.full(100, 0.01), p)
    base = best_of(lambda: models.sdves_force(t, u, sdves))
    F = plm_force(t, u, p)
    rows = {"SDVES batch (baseline)": base,
            "PLM forward": best_of(lambda: plm_force(t, u, p)),
            "PLM forward with contact": best_of(lambda: plm_force(t, u, p, contact=True)),
            "PLM inverse": best_of(lambda: plm_displacement_from_force(t, F, p))}
    print(f"\ncost on {n:.0e} non-uniform samples, {len(p.g)} modes")
    print(f"  {'':28s} {'ns/sample':>10s} {'ratio':>7s}")
    for name, sec in rows.items():
        print(f"  {name:28s} {1e9 * sec / n:10.1f} {sec / base:7.2f}")


if __name__ == "__main__":
    main()
