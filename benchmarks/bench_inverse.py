"""Inverse SDVES cost per sample against the forward model, measured in the same run.

Target (issue 7): displacement_from_force at most 30× the forward sdves_force per sample, O(N).
Each figure is the best of 3 wall times.

    python -m benchmarks.bench_inverse
"""
from __future__ import annotations

import numpy as np

import models
from benchmarks.timing import best_of


def main() -> None:
    rng = np.random.default_rng(0)
    print("| set | samples | forward ns/sample | inverse ns/sample | ratio (target ≤ 30) |")
    print("|---|---|---|---|---|")
    for name in ("2d-6d", "2d-6a", "1a", "4h"):
        p = models.preset(name)
        for n in (10**5, 10**6):
            t = np.cumsum(rng.uniform(0.1, 1.9, n) * p.tau / 500)
            u = 0.5 * p.u_c * np.sin(np.pi * t / t[-1]) ** 2 * (t < 0.6 * t[-1]) \
                + 0.5 * p.u_c * 0.9 * (t >= 0.6 * t[-1])
            F = models.sdves_force(t, u, p, u_before=0.0)
            models.displacement_from_force(t[:100], F[:100], p)  # warm up
            fwd = best_of(lambda: models.sdves_force(t, u, p, u_before=0.0))
            inv = best_of(lambda: models.displacement_from_force(t, F, p))
            print(f"| {name} | {n} | {1e9 * fwd / n:.1f} | {1e9 * inv / n:.1f} | "
                  f"{inv / fwd:.1f} |")


if __name__ == "__main__":
    main()
