"""Benchmarks of the model core, printed as a table.

    python -m benchmarks.bench_models [--samples N] [--repeat R]

Every SDVES figure is measured side by side with its baselines in the same process: each of
the ``--repeat`` rounds (default 5) times the baselines and the kernel one after the other,
so all see the same load; the table gives the median over the rounds of each time and of
each ratio. Baselines on arrays of the same length:

* ``np.cumsum(u)`` (one pass: read one array, write one);
* a plain memory copy of the kernel's two inputs, ``t.copy(); u.copy()`` (read both arrays,
  write as many bytes into fresh arrays: the physical limit of any kernel over them).

Rows (N = 10^7 samples by default, ~1500 samples per window, Table II set 1a):

* batch ``sdves_force`` on a non-uniform grid (steps uniform in [0.5, 1.5]·mean);
* batch on a uniform clock as recorded, t = t0 + i·dt in floating point (steps equal to a
  few ulps: the uniform-step path with its first-order correction), and on an exactly
  uniform grid (integer seconds: the uniform path, bit for bit the general one);
* cost per sample for 10, 10^3 and 10^5 samples per window (should stay flat);
* ``SDVESStream`` in blocks of 100 samples against the batch call on the same data;
* the inverse (``displacement_from_force``) against the forward call on the same data;
* the classic models (Kelvin–Voigt, Maxwell, SLS): samples/s.

Targets (issues 2, 7, 28): batch <= 6x cumsum on non-uniform grids, <= 4x on uniform ones;
stream <= 3x batch; inverse <= 30x forward. Single-threaded numba kernels (ahead-of-time
module when built, see README); the warm-up excludes any JIT compilation.
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics

import numpy as np

from benchmarks.timing import interleaved, median_ratio, median_wall, wall
from models import (
    SDVESStream,
    displacement_from_force,
    kv_force,
    maxwell_force,
    preset,
    sdves_force,
    sls_force,
)
from models._kernels import backend


def trace(n: int, mean_step: float, seed: int = 1):
    """Non-uniform grid (steps uniform in [0.5, 1.5]·mean_step) and a positive, noisy,
    slowly cycling displacement in m."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.5, 1.5, n) * mean_step)
    return t, displacement(t, 3000.0 * mean_step, rng)


def displacement(t, period: float, rng) -> np.ndarray:
    """1.5 mm ± 1 mm sine of ``period`` s plus 1 µm of white noise (m)."""
    return 1.5e-3 + 1.0e-3 * np.sin(2 * np.pi * t / period) + 1e-6 * rng.standard_normal(
        t.shape[0])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=float, default=1e7, help="samples in the batch runs")
    ap.add_argument("--stream-samples", type=float, default=2e6,
                    help="samples in the streaming and inverse comparisons")
    ap.add_argument("--repeat", type=int, default=5, help="rounds of side-by-side timings")
    args = ap.parse_args(argv)
    n, n_small, reps = int(args.samples), int(args.stream_samples), args.repeat
    base = preset("1a")                                  # Table II, τ = 1500 s
    rows = []

    print(f"# softrig model benchmarks — {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, Python {platform.python_version()}, NumPy {np.__version__}, "
          f"kernels: {backend().name}")
    print(f"# {n:.3g} samples per batch run; median of {reps} side-by-side rounds; "
          f"load average {os.getloadavg()[0]:.2f}\n")

    # --- the batch kernel against its baselines, on three grids, ~1500 samples per window
    t, u = trace(n, 1.0)
    rng = np.random.default_rng(2)
    clock = 1000.0 + np.arange(n) * 0.01                  # 100 S/s as recorded (float steps)
    u_clock = displacement(clock, 30.0, rng)
    exact = np.arange(n) * 1.0                            # integer seconds: exactly uniform
    u_exact = displacement(exact, 3000.0, rng)
    p, p_clock = base.replace(tau=1500.0), base.replace(tau=15.0)
    grids = {
        "non-uniform grid": (lambda: sdves_force(t, u, p), 6.0),
        "uniform clock t0 + i·dt (float)": (lambda: sdves_force(clock, u_clock, p_clock), 4.0),
        "uniform, exact (integer s)": (lambda: sdves_force(exact, u_exact, p), 4.0),
    }
    fns = {"cumsum": lambda: np.cumsum(u), "copy": lambda: (t.copy(), u.copy())}
    fns.update({name: fn for name, (fn, _) in grids.items()})
    times = interleaved(fns, reps, wall)
    t_cum, t_copy = statistics.median(times["cumsum"]), statistics.median(times["copy"])
    rows.append(("np.cumsum(u) (same length, same rounds)", f"{n / t_cum:.3g}",
                 f"{1e9 * t_cum / n:.1f}", "1", f"{t_cum / t_copy:.2f}", "", ""))
    rows.append(("memory copy t.copy(), u.copy()", f"{n / t_copy:.3g}",
                 f"{1e9 * t_copy / n:.1f}", f"{t_copy / t_cum:.2f}", "1", "", ""))
    for name, (_, target) in grids.items():
        dt = statistics.median(times[name])
        rc = median_ratio(times[name], times["cumsum"])
        rm = median_ratio(times[name], times["copy"])
        rows.append((f"sdves_force batch, {name}", f"{n / dt:.3g}", f"{1e9 * dt / n:.1f}",
                     f"{rc:.2f}", f"{rm:.2f}", f"<= {target:g}× cumsum",
                     "ok" if rc <= target else "MISSED"))

    # --- cost per sample against samples per window
    per = []
    for spw in (10, 1_000, 100_000):
        q = base.replace(tau=float(spw))
        sdves_force(t[:1000], u[:1000], q)
        sdves_force(t, u, q)
        dt = median_wall(lambda: sdves_force(t, u, q), 3)
        per.append(dt / n)
        rows.append((f"sdves_force batch, {spw:g} samples/window", f"{n / dt:.3g}",
                     f"{1e9 * dt / n:.1f}", "", "", "flat", ""))
    rows[-1] = rows[-1][:6] + (f"max/min {max(per) / min(per):.2f}",)

    # --- streaming in blocks of 100, and the inverse, against the batch call
    ts, us = t[:n_small], u[:n_small]
    F = sdves_force(ts, us, p, u_before=0.0)

    def stream() -> None:
        s = SDVESStream(p, u_before=float(us[0]))
        push = s.push
        for i in range(0, n_small, 100):
            push(ts[i:i + 100], us[i:i + 100])

    times = interleaved({"batch": lambda: sdves_force(ts, us, p),
                         "stream": stream,
                         "forward": lambda: sdves_force(ts, us, p, u_before=0.0),
                         "inverse": lambda: displacement_from_force(ts, F, p)}, reps, wall)
    for name, ref, target, label in (
            ("stream", "batch", 3.0, f"SDVESStream, blocks of 100 ({n_small:.2g} samples)"),
            ("inverse", "forward", 30.0, f"displacement_from_force ({n_small:.2g} samples)")):
        dt = statistics.median(times[name])
        ratio = median_ratio(times[name], times[ref])
        rows.append((label, f"{n_small / dt:.3g}", f"{1e9 * dt / n_small:.1f}",
                     f"{ratio:.2f}× {ref}", "", f"<= {target:g}× {ref}",
                     "ok" if ratio <= target else "MISSED"))

    # --- classic models
    for name, fn, pars in (("kv_force", kv_force, (2e3, 50.0)),
                           ("maxwell_force", maxwell_force, (2e3, 50.0)),
                           ("sls_force", sls_force, (1e3, 2e3, 50.0))):
        fn(t[:1000], u[:1000], *pars)
        fn(t, u, *pars)
        dt = median_wall(lambda: fn(t, u, *pars), 3)
        rows.append((name, f"{n / dt:.3g}", f"{1e9 * dt / n:.1f}", "", "", ">= 2e7/s",
                     "ok" if n / dt >= 2e7 else "MISSED"))

    head = ("benchmark", "samples/s", "ns/sample", "× cumsum", "× copy", "target", "status")
    widths = [max(len(str(r[i])) for r in rows + [head]) for i in range(len(head))]
    print("| " + " | ".join(h.ljust(w) for h, w in zip(head, widths)) + " |")
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    for r in rows:
        print("| " + " | ".join(str(c).ljust(w) for c, w in zip(r, widths)) + " |")
    print(f"\n# load average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
